"""One CA (and a second, foreign one) for the security tests, with an identity per role of
deploy/zenoh-router-acl.json5: made once per session, in the session's temporary folder."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from metric.zenoh_config import ZenohTLS
from tests.utils.tls import CertificateAuthority, Identity

ROLES = ("dpn-router", "dpn-service", "dpn-sim-worker", "dpn-learner", "dpn-ops", "stranger")


@dataclass(frozen=True)
class PKI:
    ca: CertificateAuthority
    ids: dict[str, Identity]
    foreign: Identity
    """A certificate of another CA, named like a sim worker, next to our CA's certificate: what an
    outsider who copied the (public) CA certificate could show."""

    def tls(self, role: str) -> ZenohTLS:
        identity = self.ids[role]
        return ZenohTLS(identity.ca, identity.cert, identity.key)


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory) -> PKI:
    folder = tmp_path_factory.mktemp("pki")
    ca = CertificateAuthority(folder / "ours", "dpn")
    other = CertificateAuthority(folder / "theirs", "other").issue("dpn-sim-worker")
    return PKI(ca, {role: ca.issue(role) for role in ROLES}, Identity(ca.path, other.cert, other.key))
