#!/bin/bash
# Runs ablation rows two at a time: each line of the queue file is "<tag>|<dpn train options>".
# usage: experiments/queue.sh QUEUE_FILE
cd "$(dirname "$0")/.." || exit 1
while IFS='|' read -r tag opts; do
  [ -z "$tag" ] && continue
  slug=$(echo "$tag" | tr -c 'A-Za-z0-9' '-')
  # shellcheck disable=SC2086
  .venv/bin/python experiments/ablation.py --tag "$tag" -- $opts --threads 1 --repo runs/models \
    --name "$slug" --out "runs/$slug" > "runs/logs/$slug.log" 2>&1 &
  while [ "$(jobs -rp | wc -l)" -ge 2 ]; do sleep 5; done
done < "$1"
wait
