"""Plain-text and JSON rendering shared by the commands."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path


def fmt(value, spec: str = ".2f", unit: str = "") -> str:
    """A number for a table; ``None``/inf print as ``inf``, NaN as ``-``."""
    if value is None:
        return "inf"
    if isinstance(value, float) and math.isnan(value):
        return "-"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return f"{value:{spec}}{unit}"


def loops_table(loops: dict[str, dict]) -> str:
    """One line per loop: band, DC, GM, PM and stability (``loops`` as in the JSON)."""
    lines = [f"  {'loop':11s} {'band Hz':>9s} {'DC dB':>7s} {'GM dB':>8s} {'@ Hz':>8s} {'PM deg':>8s} "
             f"{'@ Hz':>7s}  stable"]
    for kind, m in loops.items():
        band = fmt(m["band_hz"], ".3f") + ("*" if m.get("capped") else " ")
        lines.append(
            f"  {kind:11s} {band:>9s} {fmt(m['dc_db'], '+.2f'):>7s} {fmt(m['gm_db']):>8s} "
            f"{fmt(m['gm_hz'] if m['gm_hz'] is not None else float('nan'), '.2f'):>8s} "
            f"{fmt(m['pm_deg']):>8s} {fmt(m['pm_hz'] if m['pm_hz'] is not None else float('nan'), '.2f'):>7s}  "
            f"{'yes' if m['stable'] else 'NO (margins meaningless)'}"
        )
    if any(m.get("capped") for m in loops.values()):
        lines.append("  * band capped at the Nyquist frequency")
    return "\n".join(lines)


def crossings_lines(crossings: list[dict], indent: str = "    ") -> list[str]:
    out = []
    for c in crossings:
        if c["type"] == "gain":
            dm = c.get("delay_margin_s")
            dm_txt = f", delay margin {dm * 1e3:.2f} ms" if dm is not None else ""
            out.append(f"{indent}|L| = 1   at {c['freq_hz']:9.4f} Hz: PM {c['pm_deg']:+8.2f}°{dm_txt}")
        else:
            out.append(f"{indent}∠L = -180° at {c['freq_hz']:9.4f} Hz: GM {c['gm_db']:+8.2f} dB")
    return out or [f"{indent}(no crossings)"]


def format_evaluation(result: dict) -> str:
    """The readable report of ``compdesign evaluate``."""
    comp = result["compensator"]
    from .compensator import Compensator

    lines = [f"axis {result['axis']} · arch {result['arch']}"]
    if comp:
        c = Compensator(**comp)
        lines.append(f"  C(s) = {c.zpk_string()}")
        lines += [f"    {s}" for s in c.describe_sections()]
    else:
        lines.append("  no compensator (C = 1)")
    lines.append("")
    lines.append(loops_table(result["loops"]))
    lines.append("")
    for kind, m in result["loops"].items():
        lines.append(f"  crossings, {kind} loop:")
        lines += crossings_lines(m["crossings"])
    lines.append("")
    ver = {k: m["verification"] for k, m in result["loops"].items()}
    worst = max(ver.values(), key=lambda v: v["grid_points"])
    state = "ok" if result["verified"] else "FAILED"
    lines.append(f"  grid verification ({worst['grid_points']} points): {state}; largest change "
                 f"band {max(v['band_rel_change'] for v in ver.values()):.1e} rel, "
                 f"GM {max(v['gm_db_change'] for v in ver.values()):.1e} dB, "
                 f"PM {max(v['pm_deg_change'] for v in ver.values()):.1e}°")
    return "\n".join(lines)


def to_json(obj) -> str:
    """Strict JSON: non-finite floats become ``null``."""
    return json.dumps(_clean(obj), indent=2, allow_nan=False)


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):  # numpy scalars
        return _clean(obj.item())
    return obj


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write a file atomically: a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **({} if mode == "wb" else {"encoding": "utf-8"})) as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def format_design(result: dict, paths: list[str] = ()) -> str:
    """The readable summary of ``compdesign design`` (from the result JSON)."""
    from .compensator import Compensator

    c = Compensator(**result["compensator"])
    ver, des = result["verification"], result["design_loop"]
    cons = result["constraints"]
    peak = "none" if cons["max_gain_db"] is None else f"{cons['max_gain_db']:g} dB"
    lines = [
        f"axis {result['axis']} · arch {result['arch']} · backend {result['solver']['backend']} · "
        f"seed {result['solver']['seed']}",
        f"  constraints: GM ≥ {cons['min_gm_db']:g} dB, PM ≥ {cons['min_pm_deg']:g}°, peak |C| ≤ {peak}, "
        f"stable; design loop {des['loop']} (corridor ±{des['corridor_db']:g} dB)",
        "",
        f"  C(s) = {c.zpk_string()}",
        *[f"    {s}" for s in c.describe_sections()],
        f"    peak gain {ver['peak_gain_db']:.2f} dB",
        "",
        loops_table(result["loops"]),
        "",
        "  active: " + ("; ".join(result["active_constraints"]) or "none"),
        f"  verification (exact discrete loop, T = {ver['sample_period_s'] * 1e3:g} ms, {ver['grid_points']} "
        f"points): {'PASS' if ver['passed'] else 'FAIL'} — band {ver['band_hz']:.3f} Hz, GM {fmt(ver['gm_db'])} dB,"
        f" PM {fmt(ver['pm_deg'])}°, {'stable' if ver['stable'] else 'UNSTABLE'}"
        + ("" if ver["passed"] else " — failed: " + ", ".join(k for k, v in ver["checks"].items() if not v)),
        f"  time: design {result['timings_s']['design']:.2f} s, verification {result['timings_s']['verification']:.2f}"
        f" s",
    ]
    rob = result.get("robust")
    if rob:
        scen, pop = rob["design_scenarios"], rob["fresh_sample"]
        lines.append(f"  robust ({rob['objective']}) over {scen['samples']} humans of {rob['range']}: band p5 "
                     f"{scen['band_p5_hz']:.2f} Hz, min {scen['band_min_hz']:.2f} Hz, meeting the constraints "
                     f"{scen['fraction_meeting_constraints']:.1%}")
        w = pop["worst"]
        lines.append(f"  fresh sample of {pop['samples']} humans: band p5 {pop['band_p5_hz']:.2f} Hz, median "
                     f"{pop['band_median_hz']:.2f} Hz, min {pop['band_min_hz']:.2f} Hz, meeting the constraints "
                     f"{pop['fraction_meeting_constraints']:.1%}; worst human: "
                     + ", ".join(f"{k}={v:.4g}" for k, v in w.items() if "." in k)
                     + f" (band {w['band_hz']:.2f} Hz, {'meets' if w['meets_constraints'] else 'FAILS'} the constraints)")
    ref = result.get("reference")
    if ref:
        rc = Compensator(**ref["compensator"])
        lines.append(f"  the problem's own compensator {rc.zpk_string()}: band {ref['band_hz']:.3f} Hz, "
                     f"GM {fmt(ref['gm_db'])} dB, PM {fmt(ref['pm_deg'])}°, peak {ref['peak_gain_db']:.2f} dB, "
                     + ("meets the constraints" if ref["passed"] else
                        "fails: " + ", ".join(k for k, v in ref["checks"].items() if not v)))
    lines += [f"  wrote {p}" for p in paths]
    return "\n".join(lines)


def summary_markdown(results: list[dict], sweeps: list[tuple[str, dict]] = ()) -> str:
    """One table of designs (result JSONs), ours against the problem's own compensator; then the sweeps."""
    lines = ["# Reference designs", "",
             "Every design below comes from `compdesign design --axis AXIS --arch ARCH` with the default "
             "constraints (GM ≥ 10 dB, PM ≥ 45°, peak |C| ≤ 20 dB, stable) and is verified on the exact "
             "discrete loop. \"seed\" is the thesis's own compensator for that case evaluated on the same "
             "model (for x, y, z the calibrated models, see `calibration-<axis>.md`). Band on the exact "
             "discrete loop, ±3 dB.", "",
             "| axis | arch | ours: band Hz | GM dB | PM ° | peak dB | verified | seed: band Hz | GM dB | PM ° "
             "| peak dB | seed meets constraints |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        v, s = r["verification"], r.get("reference")
        seed = (f"{s['band_hz']:.2f} | {fmt(s['gm_db'])} | {fmt(s['pm_deg'])} | {s['peak_gain_db']:.2f} | "
                f"{'yes' if s['passed'] else 'no (' + ', '.join(k for k, ok in s['checks'].items() if not ok) + ')'}"
                if s else "- | - | - | - | -")
        arch = r["arch"] + (f" (robust, {r['robust']['range']})" if r.get("robust") else "")
        lines.append(f"| {r['axis']} | {arch} | {v['band_hz']:.2f} | {fmt(v['gm_db'])} | {fmt(v['pm_deg'])} | "
                     f"{v['peak_gain_db']:.2f} | {'yes' if r['verified'] else 'NO'} | {seed} |")
    lines += ["", "Figures: `<axis>-<arch>.png` (transparency, loop Bode with margins, Nyquist)."]
    if sweeps:
        lines += ["", "## Sweeps", "", "`compdesign sweep evaluate` on the exact discrete loop, one row per human "
                  "(`<name>.parquet`, `<name>.summary.json`, `<name>.png`).", "",
                  "| sweep | compensator | humans | band p5 Hz | median Hz | min Hz | meeting constraints |",
                  "|---|---|---|---|---|---|---|"]
        for name, s in sweeps:
            b = s["metrics"]["band_hz"]
            lines.append(f"| {name} | {s.get('compensator_source') or 'none'} | {s['rows']} ({s['definition']['sampling']['name']}) "
                         f"| {b['p5']:.2f} | {b['median']:.2f} | {b['min']:.2f} | {s['fraction']['meets_constraints']:.1%} |")
    return "\n".join(lines) + "\n"
