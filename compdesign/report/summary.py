"""The results folder's README: every design against each problem's own compensator."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from compdesign._util import fmt
from compdesign.errors import CompdesignError

#: (min_gm_db, min_pm_deg, max_gain_db) of the problems' [design] tables, as the README's text states them
DEFAULT_CONSTRAINTS = (10.0, 45.0, 20.0)
#: axes first in the table, in this order
AXIS_ORDER = {"phi": 0, "x": 1, "y": 2, "z": 3}


def collect(folder: Path) -> tuple[list[dict], list[tuple[str, dict]]]:
    """The design results (``<axis>-<arch>*.json``, each validated) and sweep summaries of a folder."""
    from compdesign.optimize.stored import load_result, read_design

    results = []
    for path in sorted(folder.glob("*-*.json")):
        if path.name.startswith(("calibration-", "sweep-")) or path.name.endswith(".coeffs.json"):
            continue
        data = load_result(path)
        if isinstance(data, dict) and "verification" in data and "arch" in data:
            read_design(data, str(path))  # keys, hashes, spec and constraints, or one line naming the file
            results.append(data)
    if not results:
        raise CompdesignError(f"{folder}: no design results (<axis>-<arch>.json) to summarise")
    results.sort(key=lambda r: (AXIS_ORDER.get(r["axis"], 9), r["axis"], r["arch"] != "open", bool(r.get("robust"))))
    sweeps = []
    for path in sorted(folder.glob("*.summary.json")):
        try:
            sweeps.append((path.name.removesuffix(".summary.json"), json.loads(path.read_text(encoding="utf-8"))))
        except (OSError, json.JSONDecodeError) as exc:
            raise CompdesignError(f"{path}: not a sweep summary ({exc})") from None
    return results, sweeps


def collect_zwidth(folder: Path) -> list[tuple[str, dict]]:
    """The ``compdesign zwidth`` outputs (``zwidth-*.json``) of a folder: (file stem, JSON)."""
    out = []
    for path in sorted(folder.glob("zwidth-*.json")):
        try:
            out.append((path.stem, json.loads(path.read_text(encoding="utf-8"))))
        except (OSError, json.JSONDecodeError) as exc:
            raise CompdesignError(f"{path}: not a zwidth result ({exc})") from None
    return out


def summary_markdown(
    results: list[dict], sweeps: Sequence[tuple[str, dict]] = (), zwidths: Sequence[tuple[str, dict]] = ()
) -> str:
    """One table of designs (result JSONs), ours against the problem's own compensator; then the sweeps."""
    default = all(
        (r["constraints"]["min_gm_db"], r["constraints"]["min_pm_deg"], r["constraints"]["max_gain_db"])
        == DEFAULT_CONSTRAINTS
        for r in results
    )
    constraints = (
        "with the default constraints (GM ≥ 10 dB, PM ≥ 45°, peak |C| ≤ 20 dB, stable)"
        if default
        else "with the constraints of its own result file (not all the defaults GM ≥ 10 dB, PM ≥ 45°, peak |C| ≤ 20 dB)"
    )
    verified = (
        "and is verified on the exact discrete loop"
        if all(r["verified"] for r in results)
        else 'and is checked on the exact discrete loop: "verified" NO means it fails its constraints there '
        "and is no design to use"
    )
    lines = [
        "# Reference designs",
        "",
        f"Every design below comes from `compdesign design --axis AXIS --arch ARCH` {constraints} "
        f'{verified}. "thesis" is the thesis\'s own compensator for that case evaluated on the same '
        "model (for x, y, z the calibrated models, see `calibration-<axis>.md`). Band on the exact "
        "discrete loop, ±3 dB.",
        "",
        "| axis | arch | ours: band Hz | GM dB | PM ° | peak dB | verified | thesis: band Hz | GM dB | PM ° "
        "| peak dB | thesis's meets constraints |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        v, s = r["verification"], r.get("reference")
        own = (
            f"{s['band_hz']:.2f} | {fmt(s['gm_db'])} | {fmt(s['pm_deg'])} | {s['peak_gain_db']:.2f} | "
            f"{'yes' if s['passed'] else 'no (' + ', '.join(k for k, ok in s['checks'].items() if not ok) + ')'}"
            if s
            else "- | - | - | - | -"
        )
        arch = r["arch"] + (f" (robust, {r['robust']['range']})" if r.get("robust") else "")
        if r.get("spec", {}).get("transparency", "thesis") != "thesis":
            arch += f" ({r['spec']['transparency']} transparency)"
        lines.append(
            f"| {r['axis']} | {arch} | {v['band_hz']:.2f} | {fmt(v['gm_db'])} | {fmt(v['pm_deg'])} | "
            f"{v['peak_gain_db']:.2f} | {'yes' if r['verified'] else 'NO'} | {own} |"
        )
    lines += ["", "Figures: `<axis>-<arch>.png` (transparency, loop Bode with margins, Nyquist)."]
    if sweeps:
        lines += [
            "",
            "## Sweeps",
            "",
            "`compdesign sweep evaluate` on the exact discrete loop, one row per human "
            "(`<name>.parquet`, `<name>.summary.json`, `<name>.png`).",
            "",
            "| sweep | compensator | humans | band p5 Hz | median Hz | min Hz | meeting constraints |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, s in sweeps:
            b = s["metrics"]["band_hz"]
            lines.append(
                f"| {name} | {s.get('compensator_source') or 'none'} | {s['rows']} ({s['definition']['sampling']['name']}) "
                f"| {b['p5']:.2f} | {b['median']:.2f} | {b['min']:.2f} | {s['fraction']['meets_constraints']:.1%} |"
            )
    if zwidths:
        lines += [
            "",
            "## Z-width",
            "",
            "`compdesign zwidth`: the largest environment stiffness K_max [N/m] at each "
            "virtual damping B; here K_max at B = 0 and the area of the region over the damping grid "
            "(`<name>.json`, one outline per compensator in `<name>.png`).",
            "",
            "| Z-width | criterion | humans | compensator | K_max at B = 0 N/m | area N²·s/m² |",
            "|---|---|---|---|---|---|",
        ]
        for name, z in zwidths:
            for r in [z, *z.get("compare", [])]:
                k0 = r["k_max_at_zero_damping"]
                lines.append(
                    f"| [{name}]({name}.png) | {z['criterion']} | {z['humans']} ({z['human']}) | "
                    f"{r['label']} | {'none' if k0 is None else f'{k0:.0f}'} | {r['area']:.4g} |"
                )
    return "\n".join(lines) + "\n"
