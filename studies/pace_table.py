"""The markdown table of ``results/studies/pace.jsonl`` (what docs/learning.md shows).

    python studies/pace_table.py [results/studies/pace.jsonl]

One row per measurement (label, seed), one column per evaluated step: duty cycle within 10 deg /
RMS error (deg), both the mean over the six evaluation states over the evaluation horizon; a last
column for the final model over the full T when it was evaluated there.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main() -> None:
    path = Path(sys.argv[1] if len(sys.argv) > 1 else "results/studies/pace.jsonl")
    rows: dict[tuple[str, int], dict] = {}
    steps: set[int] = set()
    for line in path.read_text().splitlines():
        r = json.loads(line)
        key = (r["label"], r["seed"])
        d = rows.setdefault(key, {"set": r["set"], "trainer": r["trainer"], "pts": {}, "full": None})
        if r["horizon_s"] > 300.0:
            d["full"] = r
        else:
            d["pts"][r["step"]] = r
            steps.add(r["step"])
    cols = sorted(steps)
    print("| variant | seed | " + " | ".join(f"{s // 1000}k" for s in cols) + " | final, full T |")
    print("| --- | ---: |" + " ---: |" * (len(cols) + 1))
    for (label, seed), d in rows.items():
        cells = [f"{d['pts'][s]['duty_cycle']:.3f} / {d['pts'][s]['rms_deg']:.1f}" if s in d["pts"] else ""
                 for s in cols]
        full = d["full"]
        cells.append(f"{full['duty_cycle']:.3f} / {full['rms_deg']:.1f}" if full else "")
        print(f"| {label} | {seed} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
