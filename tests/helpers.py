"""Shared by the tests: the CLI as a subprocess and the pinned phi designs."""

from __future__ import annotations

import re
import subprocess
import sys

from compdesign import Compensator

#: the default phi designs (`compdesign design --axis phi --arch ARCH`, random seed 0), pinned so
#: that tests do not follow the optimiser; both hold the peak-gain constraint 1e-4 dB below 20 dB
DESIGNS = {
    "open": Compensator(
        0.9664904644122607, (3.4674219866771048, 1999.9999626047806), (96.82543584844578, 96.82543584844578)
    ),
    "closed": Compensator(
        3.907002144294552, (17.38959416128779, 1806.7115238256022), (360.57782580180316, 360.57782576663027)
    ),
}


#: an absolute path of some machine: home, root or temporary folders, a work tree, a drive letter
MACHINE_PATH = re.compile(r"/(?:home|root|tmp|work)/|[A-Z]:\\\\")


def run(*args: str, cwd=None) -> subprocess.CompletedProcess:
    """``python -m compdesign ARGS`` with captured text output."""
    return subprocess.run([sys.executable, "-m", "compdesign", *args], capture_output=True, text=True, cwd=cwd)


def write_result(path, arch: str, **spec_overrides) -> dict:
    """The pinned phi design for ``arch`` as a result file (its spec with ``spec_overrides``)."""
    from compdesign import load_problem
    from compdesign._util import to_json
    from compdesign.optimize.result import finalize
    from compdesign.optimize.spec import DesignSpec

    phi = load_problem("phi")
    spec = DesignSpec.from_problem(phi, arch, **spec_overrides)
    data = finalize(phi, "phi", spec, "auto", spec.theta(DESIGNS[arch]), {}, {}).to_dict()
    path.write_text(to_json(data) + "\n")
    return data
