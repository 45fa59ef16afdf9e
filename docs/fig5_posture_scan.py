"""How much the Figure 5 numbers depend on the start posture, which the paper does not give.

Runs the fig5_adaptation study (without the NLP optimum) from each posture of a small grid
and prints the fit's variance explained and the cost reduction; postures that put a target
outside the physiological joint ranges are reported and skipped. docs/reproduction.md
(section 4) quotes the output of:

    python docs/fig5_posture_scan.py
"""
from __future__ import annotations

import math

from hocp.errors import SpecError
from hocp.studies import STUDIES


def main() -> None:
    st = STUDIES["fig5_adaptation"]
    print(f"{'q1 (deg)':>8} {'q2 (deg)':>8} {'r2 pdd':>7} {'r2 r':>6} {'reduction':>9}")
    for q1 in (30, 45, 60):
        for q2 in (100, 105, 110):
            o = {**st.defaults, "start_posture": [math.radians(q1), math.radians(q2)], "compute_optimum": False}
            try:
                st.validate(o)
            except SpecError as exc:
                print(f"{q1:>8} {q2:>8}   skipped: {exc}")
                continue
            s = st.run(o).study
            print(f"{q1:>8} {q2:>8} {s['r2_accel']:>7.3f} {s['r2_cost']:>6.3f} {s['cost_reduction']:>9.3f}")


if __name__ == "__main__":
    main()
