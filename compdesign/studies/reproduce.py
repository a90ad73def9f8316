"""The thesis's simulation results (chapter II), side by side with ours.

Cases A to D are the four architectures of Figure 2-5 on the phi model of
Table 2-1, with the simulation compensators C_h1 (case B) and C_h2 (case D).
Published values: the band and PM of the continuous loop (Table 2-2 and the text
of each case) and the GM of the discrete loop (Table 2-3 and the text).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from compdesign.analysis.evaluation import evaluate

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: tolerances of the reproduction: band relative, PM [deg], GM [dB]
BAND_REL_TOL, PM_TOL_DEG, GM_TOL_DB = 0.10, 2.0, 1.5


@dataclass(frozen=True)
class ThesisCase:
    """One published simulation case."""

    case: str
    arch: str
    compensated: bool
    band_hz: float  #: continuous band (Table 2-2; Figures 2-7, 2-10, 2-12, 2-15)
    pm_deg: float  #: continuous PM (Figures 2-8, 2-11, 2-13, 2-16)
    gm_db: float  #: discrete GM (Table 2-3; Figures 2-18, 2-20, 2-22, 2-24)
    description: str


THESIS_CASES = (
    ThesisCase("A", "open", False, 1.4, 50.0, 46.0, "open-loop force control"),
    ThesisCase("B", "open", True, 4.5, 84.0, 46.0, "open-loop force control + C_h1"),
    ThesisCase("C", "closed", False, 4.5, 91.0, 46.0, "closed-loop force control"),
    ThesisCase("D", "closed", True, 35.0, 119.0, 43.0, "closed-loop force control + C_h2"),
)


def reproduce(problem: Problem, transparency: str = "thesis") -> list[dict]:
    """Our figures for each case of the thesis, with deviations and pass flags.

    ``ours.band_hz`` follows ``transparency``; ``ours.bands`` holds both definitions
    on both loops. The thesis's bands are G_transp's, so the band is checked only for
    ``transparency="thesis"`` (``checks.band`` is ``None`` otherwise).
    """
    rows = []
    for case in THESIS_CASES:
        comp = problem.reference(case.arch) if case.compensated else None
        ev = evaluate(problem, case.arch, comp, loops=("continuous", "discrete"), transparency=transparency)
        cont, disc = ev.loops["continuous"].row(0), ev.loops["discrete"].row(0)
        band, pm, gm = cont["band_hz"], cont["pm_deg"], disc["gm_db"]
        checks = {
            "band": abs(band - case.band_hz) <= BAND_REL_TOL * case.band_hz if transparency == "thesis" else None,
            "pm": pm is not None and abs(pm - case.pm_deg) <= PM_TOL_DEG,
            "gm": gm is not None and abs(gm - case.gm_db) <= GM_TOL_DB,
        }
        rows.append(
            {
                "case": case.case,
                "description": case.description,
                "arch": case.arch,
                "compensator": comp.to_dict() if comp else None,
                "thesis": {"band_hz": case.band_hz, "pm_deg": case.pm_deg, "gm_db": case.gm_db},
                "definition": transparency,
                "ours": {
                    "band_hz": band,
                    "pm_deg": pm,
                    "gm_db": gm,
                    "discrete_band_hz": disc["band_hz"],
                    "discrete_pm_deg": disc["pm_deg"],
                    "bands": {
                        name: {"continuous": cont["bands"][name]["band_hz"], "discrete": disc["bands"][name]["band_hz"]}
                        for name in cont["bands"]
                    },
                },
                "deviation": {
                    "band_rel": (band - case.band_hz) / case.band_hz,
                    "pm_deg": None if pm is None else pm - case.pm_deg,
                    "gm_db": None if gm is None else gm - case.gm_db,
                },
                "pass": all(v for v in checks.values() if v is not None),
                "checks": checks,
                "verified": ev.verified,
            }
        )
    return rows
