"""The table and figure of a trade-off curve (:mod:`compdesign.optimize.tradeoff`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from compdesign._util import fmt, pyplot, save_figure


def format_tradeoff(data: dict, paths: Sequence[str] = ()) -> str:
    """One line per point: the varied value, verified band, margins, DC and (robust) the fresh figures."""
    key, robust = data["key"], data["robust"]
    lines = [
        f"tradeoff · axis {data['axis']} · arch {data['arch']} · varying {key}"
        + (f" · robust over {robust['range']}" if robust else "")
        + f" · {data['seconds']:.1f} s"
    ]
    head = f"  {key:>24s} {'verified':>8s} {'band Hz':>9s} {'GM dB':>7s} {'PM deg':>7s} {'peak dB':>7s} {'DC dB':>6s}"
    if robust:
        head += f" {'stable':>7s} {'margins':>7s} {'p5 Hz':>6s} {'p25 Hz':>6s} {'med Hz':>6s} {'min Hz':>6s} {'ε':>6s}"
    lines.append(head)
    for p in data["points"]:
        if p["infeasible"]:
            lines.append(f"  {p['value']:24.4g} {'no':>8s}  infeasible: {p['infeasible']}")
            continue
        row = (
            f"  {p['value']:24.4g} {'yes' if p['verified'] else 'NO':>8s} {p['band_hz']:9.3f} "
            f"{fmt(p['gm_db']):>7s} {fmt(p['pm_deg']):>7s} {p['peak_gain_db']:7.2f} {p['dc_db']:+6.2f}"
        )
        if robust:
            f, b = p["fresh"], p["scenario_bound"]
            row += (
                f" {f['fraction_stable']:7.1%} {f['fraction_meeting_constraints']:7.1%} {f['band_p5_hz']:6.2f} "
                f"{f['band_p25_hz']:6.2f} {f['band_median_hz']:6.2f} {f['band_min_hz']:6.2f} {b['epsilon']:6.3f}"
            )
        lines.append(row)
        if p.get("unmet"):
            lines.append(f"  {'':24s} not verified: {p['unmet']}")
    lines += [f"  wrote {p}" for p in paths]
    return "\n".join(lines)


def plot_tradeoff(data: dict, path: str | Path) -> Path:
    """The verified band (and, robust, the fresh p5/median/min and the fraction within the margins) against the key."""
    plt = pyplot()
    pts = [p for p in data["points"] if not p["infeasible"]]
    x = np.array([p["value"] for p in pts])
    fig, ax = plt.subplots(figsize=(7, 4.5))
    if data["robust"]:
        for name, label in (
            ("band_p5_hz", "fresh p5"),
            ("band_median_hz", "fresh median"),
            ("band_min_hz", "fresh min"),
        ):
            ax.plot(x, [p["fresh"][name] for p in pts], "o-", label=label)
        ax.set_ylabel("band of fresh humans [Hz]")
        ax2 = ax.twinx()
        ax2.plot(x, [100 * p["fresh"]["fraction_meeting_constraints"] for p in pts], "k--", label="within margins")
        ax2.set_ylabel("fresh humans within the margins [%]")
        ax2.legend(loc="lower right", fontsize=8)
    else:
        ax.plot(x, [p["band_hz"] for p in pts], "o-", label="verified band")
        ax.set_ylabel("verified band [Hz]")
    bad = [p for p in pts if not p["verified"]]
    if bad:
        ax.plot([p["value"] for p in bad], [p["band_hz"] for p in bad], "rx", label="not verified")
    ax.set_xlabel(data["key"])
    ax.set_title(f"{data['axis']} axis, {data['arch']} force control: what {data['key']} costs")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, path)
