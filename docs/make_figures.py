"""Regenerate the small PNGs of hocp's Figures 2, 4, 5, 6 and 7 that docs/reproduction.md
embeds (docs/img/figN.png), from the bundled specs with their default settings:

    python docs/make_figures.py              # all five (Figure 6 last: about a minute)
    python docs/make_figures.py fig4 fig7    # some of them

Each image is written at the largest resolution (from 90 dpi down) that keeps it under
MAX_BYTES. The numbers in the figures are the ones ``hocp run problems/<spec>.yaml`` writes.
"""
from __future__ import annotations

import io
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import hocp  # noqa: E402
from hocp.run_plots import run_figures  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
IMG = ROOT / "docs" / "img"
MAX_BYTES = 150_000
#: image name -> (spec, name of the figure in the run's figures)
FIGURES = {"fig2": ("minimal_intervention.yaml", "ucm"), "fig4": ("fig4_manipulators.yaml", "fig4"),
           "fig5": ("fig5_adaptation.yaml", "fig5"), "fig7": ("fig7_synergies.yaml", "fig7"),
           "fig6": ("fig6_arm_reaching.yaml", "fig6")}


def render(spec: str, name: str):
    study = hocp.load_study(ROOT / "problems" / spec)
    result = hocp.run_study(study)
    figs = {**result.figures, **run_figures(study, result)}
    if name not in figs:
        raise SystemExit(f"{spec} produced no figure {name!r} (have {', '.join(figs)})")
    return figs[name]


def save_small(fig, path: Path) -> tuple[int, int]:
    """PNG at the largest dpi in 90, 85, ... whose file stays under MAX_BYTES."""
    for dpi in range(90, 30, -5):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi)
        if buf.tell() <= MAX_BYTES:
            path.write_bytes(buf.getvalue())
            return dpi, buf.tell()
    raise SystemExit(f"{path.name}: no resolution keeps it under {MAX_BYTES} bytes")


def main(names: list[str]) -> None:
    unknown = set(names) - set(FIGURES)
    if unknown:
        raise SystemExit(f"unknown figure(s) {sorted(unknown)}; choose from {', '.join(FIGURES)}")
    IMG.mkdir(parents=True, exist_ok=True)
    for key in [k for k in FIGURES if not names or k in names]:
        dpi, size = save_small(render(*FIGURES[key]), IMG / f"{key}.png")
        print(f"docs/img/{key}.png: {size / 1000:.0f} kB at {dpi} dpi")


if __name__ == "__main__":
    main(sys.argv[1:])
