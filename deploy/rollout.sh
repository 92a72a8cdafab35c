#!/bin/sh
# Make one version active on every replica of the reward service: a rollout, a rollback or a pin.
#
#   DPN_ADMIN_TOKEN=... deploy/rollout.sh MODEL VERSION URL [URL...]
#   DPN_ADMIN_TOKEN=... deploy/rollout.sh reacher 2 http://10.0.0.5:8000 http://10.0.0.6:8000
#
# Each replica loads and verifies the version if needed and answers once it is active (or 409 with
# the reason it refused it, or 404 if its repository lacks it). Every replica is tried even if one
# fails; the exit status is the number of replicas that did not switch, so 0 means all did.
set -u
if [ $# -lt 3 ]; then
    echo "usage: DPN_ADMIN_TOKEN=... $0 MODEL VERSION URL [URL...]" >&2
    exit 64
fi
if [ -z "${DPN_ADMIN_TOKEN:-}" ]; then
    echo "$0: DPN_ADMIN_TOKEN is not set (the replicas' admin token)" >&2
    exit 64
fi
model=$1
version=$2
shift 2
case $version in
    '' | *[!0-9]*) echo "$0: VERSION must be a positive integer, got '$version'" >&2; exit 64 ;;
esac
failed=0
for url in "$@"; do
    # The token goes through a header file on stdin, so it never shows in `ps`.
    answer=$(printf 'Authorization: Bearer %s\n' "$DPN_ADMIN_TOKEN" | curl -sS --max-time 120 \
        -o - -w '\n%{http_code}' -X POST -H @- -H 'Content-Type: application/json' \
        -d "{\"version\": $version}" "${url%/}/v1/models/$model/activate" 2>&1)
    code=$(printf '%s\n' "$answer" | tail -n 1)
    body=$(printf '%s\n' "$answer" | sed '$d')
    if [ "$code" = 200 ]; then
        echo "$url: $model version $version active"
    else
        echo "$url: FAILED ($code): $body" >&2
        failed=$((failed + 1))
    fi
done
exit "$failed"
