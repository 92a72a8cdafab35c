"""Schemathesis hooks for fuzzing the service: SCHEMATHESIS_HOOKS=tests/reliability/schemathesis_hooks.py.

positive_data_acceptance holds that a request the schema allows is accepted. A schema can say "a
base64 string", "an npy body" and "goal_id, goal_image: optional", but not "a PNG of the served
model's size", "[H, W, 3] for a goal, [N, H, W, 3] for a batch" or "exactly one goal: goal_id (body
or query), goal_image, or goal_in_batch": docs/wire.md answers each of those with a 400. Left alone,
nearly every generated request would be such a 400, and the check would test nothing else. So the
images are real (DPN_FUZZ_IMAGE_SIZE, default 32: the tests' models), and a positive reward request
is made to name exactly one goal before it is sent. Negative cases go as generated.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import schemathesis
from hypothesis import strategies as st

from metric.wire import NPY_MEDIA_TYPE, encode_npy, encode_png

SIZE = int(os.environ.get("DPN_FUZZ_IMAGE_SIZE", "32"))
# A goal id for an npy reward request that named none (unknown ids are 404s, which is acceptance).
GOAL_ID = os.environ.get("DPN_FUZZ_GOAL_ID", "known")


def image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (1, SIZE, SIZE, 3), dtype=np.uint8)


seeds = st.integers(0, 2**32 - 1)
# `format: byte` marks every base64 PNG field of the OpenAPI (service/api/schemas.py B64Png).
schemathesis.openapi.format("byte", seeds.map(lambda seed: encode_png(image(seed)[0])))
# One image, [1, H, W, 3]: a batch to embed or reward, and a goal to put alike. The strategy cannot
# see the operation, and schemathesis takes a binary body changed after generation for a negative one.
schemathesis.openapi.media_type(NPY_MEDIA_TYPE, seeds.map(lambda seed: encode_npy(image(seed))))


@schemathesis.hook
def before_call(context: Any, case: Any, **kwargs: Any) -> None:
    meta = case.meta
    if meta is not None and meta.generation.mode.is_positive and case.operation.path == "/v1/reward":
        one_goal(case)


def one_goal(case: Any) -> None:
    """Exactly one goal, as POST /v1/reward reads them (service/api/reward.py). Only the query and a
    JSON body change, and they stay schema-valid (schemathesis checks that again)."""
    query = dict(case.query) if isinstance(case.query, dict) else {}
    if case.media_type == NPY_MEDIA_TYPE:
        # A one-row body has no image besides a goal_in_batch goal.
        query.pop("goal_in_batch", None)
        query.setdefault("goal_id", GOAL_ID)
    elif isinstance(case.body, dict):
        body = dict(case.body)
        by_id = bool(query.get("goal_id")) or bool(body.get("goal_id"))
        by_image = body.get("goal_image") is not None
        if by_id and by_image:
            query.pop("goal_id", None)
            body.pop("goal_id", None)
        elif not by_id and not by_image:
            body["goal_image"] = encode_png(image(0)[0])
        case.body = body
    case.query = query
