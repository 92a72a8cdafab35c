#!/usr/bin/env bash
# A Docker daemon for `make test-compose`: installs docker.io, docker-compose and debootstrap where
# they are missing (Debian, as root) and starts dockerd without a bridge network or iptables rules,
# so containers run only with `network_mode: host` (docs/deploy.md, "Testing the stack").
# Exit 0: `docker info` answers. Otherwise the reason is printed and the exit status is 1.
set -uo pipefail

ready() { docker info >/dev/null 2>&1; }
missing=()
command -v dockerd >/dev/null || missing+=(docker.io)
command -v docker-compose >/dev/null || missing+=(docker-compose)
command -v debootstrap >/dev/null || missing+=(debootstrap)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "deploy/dockerd.sh: ${missing[*]} missing and cannot be installed here (needs root and apt-get)" >&2
    exit 1
  fi
  echo "deploy/dockerd.sh: installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y -q "${missing[@]}" >/tmp/dpn-apt.log 2>&1 \
    || { apt-get update -q >>/tmp/dpn-apt.log 2>&1 && apt-get install -y -q "${missing[@]}" >>/tmp/dpn-apt.log 2>&1; } \
    || { tail -5 /tmp/dpn-apt.log >&2; echo "deploy/dockerd.sh: apt-get install ${missing[*]} failed" >&2; exit 1; }
fi
ready && exit 0
if [ "$(id -u)" != 0 ]; then
  echo "deploy/dockerd.sh: no Docker daemon answers and only root can start one" >&2
  exit 1
fi
echo "deploy/dockerd.sh: starting dockerd --bridge=none --iptables=false (log: /tmp/dpn-dockerd.log)"
nohup dockerd --bridge=none --iptables=false >/tmp/dpn-dockerd.log 2>&1 &
for _ in $(seq 60); do
  ready && exit 0
  sleep 0.5
done
tail -5 /tmp/dpn-dockerd.log >&2
echo "deploy/dockerd.sh: dockerd did not answer within 30 s" >&2
exit 1
