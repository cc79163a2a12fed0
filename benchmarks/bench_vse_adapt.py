"""The estimator's adaptation rules and its smoother on the sample drives (docs/vse.md, "Adaptation
that cannot hurt", "Smoother").

Per drive: the navigation filter once (the drive's own profile, as `evade replay`), then the
estimator with vse.adaptive = false (nominal), vse.adaptation = "thesis", "guarded" and
"yardstick" (the last with the smoother's pseudo-measurement, vse.smoother_pseudo_v_y = "nav"), and
with the smoother on; v_y RMSE against the drive's reference over the manoeuvre window (metrics.json's
vse.vy.rmse), theta_Fy at the end and the guarded rule's share of time adapting. The thesis'
distorted-tyre case (ch. 4.7.3: mu x2, C x1.5 on sine_manual_1g) is its own row.

    python benchmarks/bench_vse_adapt.py                      # all sample drives
    python benchmarks/bench_vse_adapt.py sine_manual_1g --set vse.yardstick_margin=20
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from evade.runner import evaluate_drive

ROOT = Path(__file__).resolve().parents[1]
DRIVES = ("dlc_manual_1g", "sine_manual_1g", "accel_dlc", "dlc_auto_15_5", "dlc_auto_15_5_snow", "evasion_brake_20")
DISTORTED = ("tyre.mu=2", "tyre.cornering_stiffness_front_npr=75000", "tyre.cornering_stiffness_rear_npr=75000",
             "vse.cond_threshold_fy=300")
CASES = {"nominal": {"vse.adaptive": False, "vse.smoother": True},
         "thesis": {"vse.adaptation": "thesis", "vse.smoother": True},
         "guarded": {"vse.adaptation": "guarded", "vse.smoother": True},
         "yardstick": {"vse.adaptation": "yardstick", "vse.smoother": True, "vse.smoother_pseudo_v_y": "nav"}}


def _f(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"


def run_case(drive: str, sets: tuple[str, ...], overlay: dict) -> dict:
    return evaluate_drive(str(ROOT / "sample_logs" / f"{drive}.mcap"), (), sets, overlay, "vse")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drives", nargs="*", default=list(DRIVES))
    ap.add_argument("--set", action="append", default=[], help="extra section.key=value for the yardstick case")
    ap.add_argument("--no-distorted", action="store_true")
    args = ap.parse_args()
    rows = [(d, ()) for d in args.drives]
    if not args.no_distorted and "sine_manual_1g" in args.drives:
        rows.append(("sine_manual_1g", DISTORTED))
    extra = {}
    for s in args.set:
        k, _, v = s.partition("=")
        extra[k] = float(v) if v.replace(".", "", 1).replace("e-", "", 1).isdigit() else v
    print("| drive | nominal v_y | thesis v_y | guarded v_y | yardstick v_y | yardstick - nominal | "
          "smoothed RTS (nominal) | smoothed with nav's v_y (yardstick) | theta_Fy end thesis / yardstick | "
          "adapting share (yardstick) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for drive, sets in rows:
        res = {name: run_case(drive, sets, {**ov, **(extra if name == "yardstick" else {})})
               for name, ov in CASES.items()}
        vy = {k: r.get("vse.vy.rmse") for k, r in res.items()}
        label = drive + (" (mu x2, C x1.5)" if sets else "")
        diff = (vy["yardstick"] - vy["nominal"] if vy["yardstick"] is not None and vy["nominal"] is not None
                else None)
        print(f"| {label} | {_f(vy['nominal'])} | {_f(vy['thesis'])} | {_f(vy['guarded'])} | {_f(vy['yardstick'])} | "
              f"{_f(diff)} | {_f(res['nominal'].get('vse.smoothed.vy.rmse'))} | "
              f"{_f(res['yardstick'].get('vse.smoothed.vy.rmse'))} | "
              f"{_f(res['thesis'].get('vse.theta_fy'))} / {_f(res['yardstick'].get('vse.theta_fy'))} | "
              f"{_f(res['yardstick'].get('vse.theta_fy_adapting_share'))} |", flush=True)


if __name__ == "__main__":
    main()
