#!/usr/bin/env bash
# A headless browser for the console tests (tests/ui): installs Debian's chromium and
# chromium-driver where they are missing (as root, with apt-get), like deploy/dockerd.sh does for
# Docker. Exit 0: both answer --version. Otherwise the reason is printed and the exit status is 1
# (the tests then skip, naming it).
set -uo pipefail

ready() { chromium --version >/dev/null 2>&1 && chromedriver --version >/dev/null 2>&1; }
ready && exit 0
missing=()
command -v chromium >/dev/null || missing+=(chromium)
command -v chromedriver >/dev/null || missing+=(chromium-driver)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "deploy/browser.sh: ${missing[*]} missing and cannot be installed here (needs root and apt-get)" >&2
    exit 1
  fi
  echo "deploy/browser.sh: installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y -q "${missing[@]}" >/tmp/dpn-apt.log 2>&1 \
    || { apt-get update -q >>/tmp/dpn-apt.log 2>&1 && apt-get install -y -q "${missing[@]}" >>/tmp/dpn-apt.log 2>&1; } \
    || { tail -5 /tmp/dpn-apt.log >&2; echo "deploy/browser.sh: apt-get install ${missing[*]} failed" >&2; exit 1; }
fi
ready && exit 0
echo "deploy/browser.sh: chromium or chromedriver is installed but does not run (see --version)" >&2
exit 1
