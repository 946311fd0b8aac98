"""Draw the README's PSNR-against-time figure from run folders.

    python tools/plot_results.py OUT.png LABEL=RUN_DIR [LABEL=RUN_DIR ...]

Each RUN_DIR is a `clnerf train` output folder; its held-out evaluations
(metrics.jsonl rows of kind "eval") become one curve. Also prints a Markdown
table of held-out PSNR at each evaluation time.
"""

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def held_out_curve(run: Path) -> list[tuple[float, float]]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()
            if line.strip()]
    return [(r["seconds"], r["psnr"]) for r in rows if r["kind"] == "eval"]


def main(argv):
    out, runs = Path(argv[0]), [a.split("=", 1) for a in argv[1:]]
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=120)
    print("| run | " + " | ".join(f"{t:g} s" for t in (10, 30, 60, 120, 180, 300)) + " |")
    print("|---|" + "---|" * 6)
    for label, folder in runs:
        curve = held_out_curve(Path(folder))
        ax.plot(*zip(*curve), "o-", ms=3, label=label)
        at = {round(s): p for s, p in curve}
        cells = [f"{at[t]:.2f}" if t in at else "" for t in (10, 30, 60, 120, 180, 300)]
        print(f"| {label} | " + " | ".join(cells) + " |")
    ax.set_xscale("log")
    ax.set_xlabel("training wall time (s), 2-core CPU, PoCL")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main(sys.argv[1:])
