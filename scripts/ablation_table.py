#!/usr/bin/env python3
"""Issue 18's measures side by side, one row per eval report (metrics.json of `detr-pose eval`).

    python3 scripts/ablation_table.py NAME=REPORT_DIR [NAME=REPORT_DIR ...]

Prints a markdown table: recall at IoU 0.5 (all objects, and those at least half visible), the found
objects' mean angle (bottle / can), bottles reversed, COCO AP / AP50, orientation AP 5/10/20, Table 1
over the s5 pairs (raw vectors; unit vectors), the top-1 pick (real objects of images, angle) and the
duplicate share. Standard library only.
"""
import json
import sys
from pathlib import Path


def fmt(value, digits=2, scale=1.0):
    return "-" if value is None else f"{value * scale:.{digits}f}"


def row(name, m):
    loc, b = m["localised"], m.get("breakdown", {})
    angles, unit = m["angle_error_deg"], m.get("angle_error_deg_unit_vectors") or {}
    top1 = m["pick"]["top1"]
    oap = m["orientation_ap"]
    dup = b.get("duplicates", {})
    cells = [
        name,
        fmt(loc["recall"], 3),
        fmt(b.get("recall_visible_half"), 3),
        f"{fmt(loc['angle_error_deg'].get('bottle'), 1)} / {fmt(loc['angle_error_deg'].get('can'), 1)}",
        fmt(loc["reversed"].get("bottle"), 1, 100.0),
        f"{m['coco']['AP']:.3f} / {m['coco']['AP50']:.3f}",
        " / ".join(fmt(oap.get(k), 1, 100.0) for k in ("5", "10", "20")),
        f"{fmt(angles.get('bottle'))} / {fmt(angles.get('can'))}; unit {fmt(unit.get('all'))}",
        f"{top1['n_matched']} of {m['n_images']}; {fmt(top1['angle_error_deg'], 1)}",
        fmt(dup.get("share"), 1, 100.0),
    ]
    return "| " + " | ".join(cells) + " |"


def main(args):
    if not args:
        sys.exit(__doc__)
    print(
        "| model | recall | recall vis>=0.5 | found angle bottle / can (deg) | bottles reversed (%) "
        "| COCO AP / AP50 | orientation AP 5/10/20 (%) | Table 1 s5 bottle / can (deg) "
        "| top-1 pick real; angle (deg) | duplicates (%) |"
    )
    print("|" + "---|" * 10)
    for arg in args:
        name, _, folder = arg.partition("=")
        path = Path(folder) / "metrics.json"
        try:
            metrics = json.loads(path.read_text())
        except (OSError, ValueError) as error:
            sys.exit(f"{path}: {error}")
        print(row(name, metrics))


if __name__ == "__main__":
    main(sys.argv[1:])
