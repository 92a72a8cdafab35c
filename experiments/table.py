"""runs/ablation.jsonl -> the Markdown ablation table of docs/ablations/elbow_trap.md (one row per run)."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    if isinstance(value, list):
        return ", ".join(f"{v:.2f}" for v in value)
    return "–" if value is None else str(value)


def main() -> None:
    path = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/ablation.jsonl")
    print(
        "| configuration | data | seed | steps | wall s | val MSE / floor (shoulder, elbow) | Spearman pairs / goals / local | moving points: tip / elbow |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for line in path.read_text().splitlines():
        row = json.loads(line)
        argv = row["argv"]
        data = argv[argv.index("--data") + 1].split("/")[-1] if "--data" in argv else "?"
        spear = " / ".join(fmt(row.get(k)) for k in ("pairs", "goals", "local"))
        points = (
            f"{row['points_tip']} / {row['points_elbow']} of {row['points_moving']}"
            if "points_moving" in row
            else "–"
        )
        print(
            f"| {row['tag']} | {data} | {row['seed']} | {row.get('steps', '–')} | {fmt(row.get('wall_s'))} | "
            f"{fmt(row.get('mse_over_floor'))} | {spear} | {points} |"
        )


if __name__ == "__main__":
    main()
