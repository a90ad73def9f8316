"""Plain-text and JSON rendering shared by the commands."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from compdesign._util import fmt

if TYPE_CHECKING:
    from compdesign.export.formats import CoefficientExport


def loops_table(loops: dict[str, dict]) -> str:
    """One line per loop: both transparency bands, DC, GM, PM and stability (``loops`` as in the JSON).

    The band of the row's chosen definition (``definition``, the objective) is marked with ``<``.
    """
    lines = [
        f"  {'loop':11s} {'thesis Hz':>10s} {'imped. Hz':>10s} {'DC dB':>7s} {'GM dB':>8s} {'@ Hz':>8s} "
        f"{'PM deg':>8s} {'@ Hz':>7s}  stable"
    ]
    chosen = "thesis"
    for kind, m in loops.items():
        chosen = m.get("definition", "thesis")
        bands = m.get("bands") or {chosen: {"band_hz": m["band_hz"], "capped": m.get("capped")}}
        cells = []
        for name in ("thesis", "impedance"):
            b = bands.get(name)
            cell = "-" if b is None else fmt(b["band_hz"], ".3f") + ("*" if b.get("capped") else "")
            cells.append(cell + ("<" if name == chosen and len(bands) > 1 else " "))
        lines.append(
            f"  {kind:11s} {cells[0]:>10s} {cells[1]:>10s} {fmt(m['dc_db'], '+.2f'):>7s} {fmt(m['gm_db']):>8s} "
            f"{fmt(m['gm_hz'] if m['gm_hz'] is not None else float('nan'), '.2f'):>8s} "
            f"{fmt(m['pm_deg']):>8s} {fmt(m['pm_hz'] if m['pm_hz'] is not None else float('nan'), '.2f'):>7s}  "
            f"{'yes' if m['stable'] else 'NO (margins meaningless)'}"
        )
    lines.append(
        f"  bands ±3 dB: thesis = G_transp (eqs. 2-13, 2-19), impedance = Z_t/Z_e under voluntary motion "
        f"(docs/transparency.md); < the one reported as band_hz ({chosen})"
    )
    if any(b.get("capped") for m in loops.values() for b in (m.get("bands") or {"": m}).values()):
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
    from compdesign.model.compensator import Compensator

    lines = [f"axis {result['axis']} · arch {result['arch']}"]
    if comp:
        c = Compensator(**comp)
        lines.append(f"  C(s) = {c.zpk_string()}")
        lines += [f"    {s}" for s in c.describe_sections()]
    else:
        lines.append("  no compensator (C = 1)")
    lines.append("")
    lines.append(loops_table(result["loops"]))
    t = result["transparency"]
    lines.append(
        f"  static stiffness (discrete loop): DC {t['dc_db']:+.2f} dB, the rendered Ze "
        f"{t['static_stiffness_error_pct']:+.1f} % off"
    )
    lines.append("")
    for kind, m in result["loops"].items():
        lines.append(f"  crossings, {kind} loop:")
        lines += crossings_lines(m["crossings"])
    lines.append("")
    ver = {k: m["verification"] for k, m in result["loops"].items()}
    worst = max(ver.values(), key=lambda v: v["grid_points"])
    state = "ok" if result["verified"] else "FAILED"
    lines.append(
        f"  grid verification ({worst['grid_points']} points): {state}; largest change "
        f"band {max(v['band_rel_change'] for v in ver.values()):.1e} rel, "
        f"GM {max(v['gm_db_change'] for v in ver.values()):.1e} dB, "
        f"PM {max(v['pm_deg_change'] for v in ver.values()):.1e}°"
    )
    if result.get("zwidth"):
        lines.append(zwidth_line(result["zwidth"]))
    return "\n".join(lines)


def _other_band(ver: dict) -> str:
    """``; impedance 1.234 Hz``: the other definition's band of a verification, if it has one."""
    chosen = ver.get("transparency", "thesis")
    other = {k: v for k, v in (ver.get("bands_hz") or {}).items() if k != chosen}
    return "".join(f"; {k} {v:.3f} Hz" for k, v in other.items())


def zwidth_line(z: dict) -> str:
    """``Z-width: …``, the largest stable stiffness at B = 0 (``compdesign zwidth`` for the whole region)."""
    k = z["k_max_at_zero_damping"]
    value = "none (unstable at every stiffness)" if k is None else f"{k:.6g} N/m"
    return f"  Z-width: largest stable stiffness at B = 0 with the nominal human {value} (exact discrete loop)"


def format_design(result: dict, paths: Sequence[str] = ()) -> str:
    """The readable summary of ``compdesign design`` (from the result JSON)."""
    from compdesign.model.compensator import Compensator

    c = Compensator(**result["compensator"])
    ver, des = result["verification"], result["design_loop"]
    cons = result["constraints"]
    peak = "none" if cons["max_gain_db"] is None else f"{cons['max_gain_db']:g} dB"
    lines = [
        f"axis {result['axis']} · arch {result['arch']} · backend {result['solver']['backend']} · "
        f"random seed {result['solver']['seed']}",
        f"  constraints: GM ≥ {cons['min_gm_db']:g} dB, PM ≥ {cons['min_pm_deg']:g}°, peak |C| ≤ {peak}, "
        f"stable; design loop {des['loop']} (corridor ±{des['corridor_db']:g} dB); objective: the "
        f"{des.get('transparency', 'thesis')} transparency's band",
        "",
        f"  C(s) = {c.zpk_string()}",
        *[f"    {s}" for s in c.describe_sections()],
        f"    peak gain {ver['peak_gain_db']:.2f} dB",
        "",
        loops_table(result["loops"]),
        "",
        "  active: " + ("; ".join(result["active_constraints"]) or "none"),
        f"  verification (exact discrete loop, T = {ver['sample_period_s'] * 1e3:g} ms, {ver['grid_points']} "
        f"points): {'PASS' if ver['passed'] else 'FAIL'} — band {ver['band_hz']:.3f} Hz "
        f"({ver.get('transparency', 'thesis')}{_other_band(ver)}), GM {fmt(ver['gm_db'])} dB,"
        f" PM {fmt(ver['pm_deg'])}°, {'stable' if ver['stable'] else 'UNSTABLE'}"
        + ("" if ver["passed"] else " — failed: " + ", ".join(k for k, v in ver["checks"].items() if not v)),
        f"  time: design {result['timings_s']['design']:.2f} s, verification {result['timings_s']['verification']:.2f}"
        f" s",
    ]
    lines.append(
        f"  static stiffness: DC {ver['dc_db']:+.2f} dB, the rendered Ze "
        f"{ver['static_stiffness_error_pct']:+.1f} % off"
        + ("" if cons.get("max_dc_error_db") is None else f" (limit ±{cons['max_dc_error_db']:g} dB)")
    )
    sens = result.get("sensitivity")
    if sens:
        lines.append(
            f"  model error ±{sens['model_error']:.0%}: band {sens['worst_band_hz']:.3f} Hz at worst "
            f"({sens['worst_ratio']:.0%} of {sens['band_hz']:.3f} Hz; {sens['worst_parameter']} "
            f"{sens['worst_sign']}{sens['model_error']:.0%})"
        )
    if result.get("zwidth"):
        lines.append(zwidth_line(result["zwidth"]))
    rob = result.get("robust")
    if rob:
        lines += robust_lines(rob)
    ref = result.get("reference")
    if ref:
        rc = Compensator(**ref["compensator"])
        lines.append(
            f"  the problem's own compensator {rc.zpk_string()}: band {ref['band_hz']:.3f} Hz"
            f"{_other_band(ref)}, "
            f"GM {fmt(ref['gm_db'])} dB, PM {fmt(ref['pm_deg'])}°, peak {ref['peak_gain_db']:.2f} dB, "
            + (
                "meets the constraints"
                if ref["passed"]
                else "fails: " + ", ".join(k for k, v in ref["checks"].items() if not v)
            )
        )
    lines += [f"  wrote {p}" for p in paths]
    return "\n".join(lines)


def robust_lines(rob: dict) -> list[str]:
    """The robust part of a design summary: coverage bound, scenarios, fresh humans, worst humans."""
    scen, pop, bound = rob["design_scenarios"], rob["fresh_sample"], rob["scenario_bound"]
    conf = bound["confidence_of_coverage"]
    lines = [
        f"  robust over {scen['samples']} scenarios of {rob['range']}: coverage {rob['coverage']:g} — "
        f"{bound['discarded']} scenario(s) may miss the margins; scenario approach (Campi–Garatti): the margins "
        f"hold on at least {1 - bound['epsilon']:.1%} of the range at confidence {1 - bound['beta']:g}"
        + (
            ""
            if conf is None
            else f", and on {rob['coverage']:.0%} of it at confidence {conf:.3f}"
            + (" (too few scenarios for that bound; see the fresh humans)" if conf < 1 - bound["beta"] else "")
        )
    ]
    drawn = "draws of the calibrated region" if rob["range"] == "calibration" else "humans"
    for label, s in (("scenarios", scen), (f"fresh sample of {pop['samples']} {drawn}", pop)):
        lines.append(
            f"  {label}: stable {s['fraction_stable']:.1%}, within the margins "
            f"{s['fraction_meeting_constraints']:.1%}; band p5 {s['band_p5_hz']:.2f} Hz, p25 "
            f"{s['band_p25_hz']:.2f} Hz, median {s['band_median_hz']:.2f} Hz, min {s['band_min_hz']:.2f} Hz"
        )
    val = rob.get("validation")
    if val:
        chosen = next(c for c in val["candidates"] if c["step"] == val["chosen_step"])
        lines.append(
            f"  validation on {val['samples']} more humans: step t = {val['chosen_step']:g} toward the coverage-"
            f"{val['direction_coverage']:g} design, "
            + (
                f"the widest objective ({chosen['objective_hz']:.3f} Hz) stable on all with within-margins "
                f"{chosen['within']:.1%} ≥ {rob['coverage']:.1%} at confidence {val['confidence']:g} (bound "
                f"{chosen['bound']:.1%})"
                if val["bound_met"]
                else f"the search's design kept: no step keeps {rob['coverage']:.1%} at confidence "
                f"{val['confidence']:g} (t = 0: within {chosen['within']:.1%}, bound {chosen['bound']:.1%})"
            )
        )
    if "coverage_lower_bound" in pop:
        lines.append(
            f"  fresh {drawn} within the margins: at least {pop['coverage_lower_bound']:.1%} of the range at "
            f"confidence {pop['coverage_confidence']:g} (Clopper–Pearson; the draws are independent of the design)"
        )
    lines.append(f"  worst fresh {drawn}:")
    for w in pop["worst_humans"]:
        lines.append(
            "    "
            + ", ".join(f"{k}={v:.4g}" for k, v in w.items() if "." in k)
            + f": band {w['band_hz']:.2f} Hz, {'meets' if w['meets_constraints'] else 'FAILS'} the constraints"
        )
    return lines


def _stat_line(name: str, s: dict) -> str:
    return (
        f"  {name:9s} min {fmt(s['min'], '.3f'):>8s}   p5 {fmt(s['p5'], '.3f'):>8s}   "
        f"median {fmt(s['median'], '.3f'):>8s}   max {fmt(s['max'], '.3f'):>8s}"
    )


def format_sweep_summary(summary: dict) -> str:
    """The readable report of ``compdesign sweep evaluate|design``."""
    d = summary["definition"]
    s = d["sampling"]
    how = (
        f"{s['name']}, {s['method']}, seed {s['seed']}"
        if s["method"] != "grid"
        else "grid "
        + " × ".join(f"{p['key']} {p['low']:g}..{p['high']:g} ({n})" for p, n in zip(s["parameters"], s["points"]))
    )
    lines = [f"{summary['command']} · axis {d['axis']} · arch {d['arch']} · {summary['rows']} rows ({how})"]
    names = {
        "band_hz": "band Hz",
        "band_thesis_hz": "thesis Hz",
        "band_impedance_hz": "imped. Hz",
        "gm_abs_db": "|GM| dB",
        "pm_deg": "PM deg",
    }
    if summary["command"] == "sweep evaluate":
        from compdesign.model.compensator import Compensator

        comp, source = d["compensator"], summary["compensator_source"]
        lines.append("  compensator: " + (source if comp is None else f"{Compensator(**comp).zpk_string()} ({source})"))
    lines.append(
        f"  band Hz is the {d.get('transparency', 'thesis')} transparency's; thesis Hz and imped. Hz: both "
        f"definitions (docs/transparency.md)"
    )
    lines += [_stat_line(names.get(k, k), v) for k, v in summary["metrics"].items()]
    frac = summary["fraction"]
    if "meets_constraints" in frac:
        c = d["constraints"]
        lines.append(
            f"  stable {frac['stable']:.1%} · |GM| ≥ {c['min_gm_db']:g} dB {frac['gm_ok']:.1%} · "
            f"PM ≥ {c['min_pm_deg']:g}° {frac['pm_ok']:.1%} · "
            f"all constraints {frac['meets_constraints']:.1%}"
        )
    else:
        lines.append(f"  verified designs {frac['verified']:.1%}")
    worst = summary["worst"]["band_hz"]
    params = ", ".join(f"{k}={v:.4g}" for k, v in worst["parameters"].items())
    lines.append(f"  narrowest band {worst['band_hz']:.3f} Hz at sample {worst['sample']}: {params}")
    chunks = summary["chunks"]
    reused = f", {chunks['reused']} reused (--resume)" if chunks["reused"] else ""
    lines.append(f"  {summary['execution']}, {chunks['count']} chunks{reused}, {summary['timings_s']['total']:.2f} s")
    lines += [f"  wrote {p}" for p in (summary["table"], summary["summary"], *summary["figures"])]
    return "\n".join(lines)


def format_export_summary(export: CoefficientExport, paths: list[Path]) -> str:
    """What ``compdesign export`` prints: realisation, float64/float32 figures, files."""
    d, ver = export.design, export.verification
    cons = ver["constraints"]
    peak = "none" if cons["max_gain_db"] is None else f"{cons['max_gain_db']:g} dB"
    lines = [
        f"{d.name}: C(s) = {d.compensator.zpk_string()}",
        f"  {export.method} at T = {d.problem.T * 1e3:g} ms, {len(export.sos)} {export.stages} stage(s)"
        + (", PI force controller: 1 stage (integrator)" if export.pi_sos is not None else ""),
        f"  verified on the exact discrete loop ({ver['float64']['grid_points']} frequencies; |GM| >= "
        f"{cons['min_gm_db']:g} dB, PM >= {cons['min_pm_deg']:g} deg, peak <= {peak}, stable):",
        f"    {'':8s} {'band Hz':>10s} {'GM dB':>10s} {'PM deg':>10s} {'peak dB':>10s}  stable",
    ]
    for label in ("float64", "float32"):
        v = ver[label]
        lines.append(
            f"    {label:8s} {v['band_hz']:10.5f} {fmt(v['gm_db'], '.5f'):>10s} {fmt(v['pm_deg'], '.5f'):>10s} "
            f"{v['peak_gain_db']:10.5f}  {'yes' if v['stable'] else 'NO'}"
        )
    lines += [f"  wrote {p}" for p in paths]
    return "\n".join(lines)


def format_reproduction(rows: list[dict]) -> str:
    """``compdesign reproduce``: the thesis's cases beside ours."""
    from compdesign.studies.reproduce import BAND_REL_TOL, GM_TOL_DB, PM_TOL_DEG

    definition = rows[0].get("definition", "thesis") if rows else "thesis"
    head = (
        f"{'case':4s} {'architecture':34s} {'band Hz (cont.)':>24s} {'PM deg (cont.)':>22s} "
        f"{'GM dB (discrete)':>22s}  ok   {'both bands, cont.':>18s}"
    )
    sub = (
        f"{'':4s} {'':34s} {'thesis':>7s} {'ours':>7s} {'dev':>8s} {'thesis':>6s} {'ours':>7s} {'dev':>7s} "
        f"{'thesis':>6s} {'ours':>7s} {'dev':>7s}      {'thesis':>8s} {'imped.':>8s}"
    )
    lines = ["Simulation results of the thesis (chapter II, Tables 2-2, 2-3) vs compdesign, phi axis", "", head, sub]
    for r in rows:
        s, o, d = r["thesis"], r["ours"], r["deviation"]
        both = o.get("bands", {})
        lines.append(
            f"{r['case']:4s} {r['description']:34s} {s['band_hz']:7.2f} {o['band_hz']:7.3f} {d['band_rel']:+7.1%} "
            f"{s['pm_deg']:6.1f} {o['pm_deg']:7.2f} {d['pm_deg']:+7.2f} "
            f"{s['gm_db']:6.1f} {o['gm_db']:7.2f} {d['gm_db']:+7.2f}  {'yes' if r['pass'] else 'NO ':3s}  "
            f"{fmt(both.get('thesis', {}).get('continuous'), '.3f'):>8s} "
            f"{fmt(both.get('impedance', {}).get('continuous'), '.3f'):>8s}"
        )
    lines += [
        "",
        f"tolerances: band ±{BAND_REL_TOL:.0%}, PM ±{PM_TOL_DEG:g}°, GM ±{GM_TOL_DB:g} dB; "
        f"band and PM on the continuous loop, GM on the exact discrete loop",
    ]
    if definition != "thesis":
        lines.append(
            f"'ours' band: the {definition} transparency. The thesis published bands of G_transp only, so the "
            f"band is not checked (ok: PM and GM)."
        )
    return "\n".join(lines)
