import numpy as np
import pytest

from compdesign import load_problem


@pytest.fixture(scope="session")
def phi():
    return load_problem("phi")


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


@pytest.fixture(scope="session")
def results(phi, tmp_path_factory):
    """The pinned phi designs as result files, built by the optimiser's own finalisation: arch → path."""
    from helpers import DESIGNS

    from compdesign._util import to_json
    from compdesign.optimize.result import finalize
    from compdesign.optimize.spec import DesignSpec

    folder = tmp_path_factory.mktemp("results")
    paths = {}
    for arch, comp in DESIGNS.items():
        spec = DesignSpec.from_problem(phi, arch)
        result = finalize(phi, "phi", spec, "auto", spec.theta(comp), {}, {})
        assert result.verified
        paths[arch] = folder / f"phi-{arch}.json"
        paths[arch].write_text(to_json(result.to_dict()) + "\n")
    return paths
