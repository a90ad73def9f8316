"""Named ranges, their validation, and the sample tables (Sobol, Latin hypercube, grid)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compdesign import CompdesignError, load_problem
from compdesign.model.problem import SWEEPABLE
from compdesign.model.ranges import (
    ParameterRange,
    SampleSpace,
    default_ranges_path,
    load_ranges,
    parse_grid,
)

HUMAN = ("Ma", "ba", "ka", "bf", "kf")
#: docs/references.md §3, suggested named ranges, literature row
LITERATURE = {"Ma": (0.02, 4.0), "ba": (3.0, 120.0), "ka": (2.0, 600.0), "bf": (0.5, 25.0), "kf": (20.0, 1100.0)}


def write(tmp_path, text, name="mine.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_thesis_neighbourhood_is_table_2_1_times_or_over_two():
    rng = load_ranges("thesis-neighbourhood", SWEEPABLE)
    human = load_problem("phi").human
    assert [p.key for p in rng.parameters] == [f"human.{k}" for k in HUMAN]
    for p, name in zip(rng.parameters, HUMAN):
        nominal = getattr(human, name)
        assert (p.low, p.high) == (nominal / 2, nominal * 2)
        assert p.distribution == "log-uniform" and "Table 2-1" in p.source


def test_literature_range_and_citations():
    rng = load_ranges("literature", SWEEPABLE)
    assert {p.key: (p.low, p.high) for p in rng.parameters} == {f"human.{k}": v for k, v in LITERATURE.items()}
    sources = " ".join(p.source for p in rng.parameters)
    for cite in ("Fu & Cavusoglu 2012", "Hajian & Howe 1997", "Kuchenbecker 2006", "Israr et al. 2006"):
        assert cite in sources
    assert all(p.source for p in rng.parameters)


def test_default_file_is_found_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert default_ranges_path().name == "human-ranges.toml"
    assert load_ranges("literature", SWEEPABLE).name == "literature"


def test_own_file_any_sweepable_key_and_nested_tables(tmp_path):
    path = write(
        tmp_path,
        '[stiff]\ndescription = "x"\n[stiff."environment.Ze"]\nlow = 50\nhigh = 400\n'
        'distribution = "uniform"\nsource = "CHAI3D limits"\n'
        '[stiff.force_control.Ki]\nlow = 0\nhigh = 50\ndistribution = "uniform"\n',
    )
    rng = load_ranges(f"{path}:stiff", SWEEPABLE)
    assert [(p.key, p.low, p.high, p.distribution) for p in rng.parameters] == [
        ("environment.Ze", 50.0, 400.0, "uniform"),
        ("force_control.Ki", 0.0, 50.0, "uniform"),
    ]
    assert rng.parameters[0].source == "CHAI3D limits"


@pytest.mark.parametrize(
    "body, message",
    [
        ('[r."human.kq"]\nlow = 1\nhigh = 2\n', "r.human.kq: human.kq cannot be swept"),
        ('[r."design.min_pm_deg"]\nlow = 1\nhigh = 2\n', "r.design.min_pm_deg: design.min_pm_deg cannot be swept"),
        ('[r."human.kf"]\nlow = 5\nhigh = 2\n', "r.human.kf: needs low < high"),
        ('[r."human.kf"]\nlow = 2\nhigh = 2\n', "r.human.kf: needs low < high"),
        ('[r."force_control.Ki"]\nlow = 0\nhigh = 2\n', "r.force_control.Ki: a log-uniform range needs low > 0"),
        ('[r."human.kf"]\nlow = -1\nhigh = 2\ndistribution = "uniform"\n', "r.human.kf: human.kf must be a positive"),
        ('[r."human.kf"]\nlow = 1\nhigh = 2\ndistribution = "normal"\n', "unknown distribution 'normal'"),
        ('[r."human.kf"]\nlow = 1\nhigh = 2\nmean = 3\n', "r.human.kf: unknown field 'mean'"),
        ('[r."human.kf"]\nlow = 1\n', "r.human.kf: missing high"),
        ('[r."human.kf"]\nlow = "a"\nhigh = 2\n', "r.human.kf: low must be a finite number"),
        ('[r."human.kf"]\nlow = 1\nhigh = 2\nsource = 3\n', "r.human.kf: source must be a string"),
        ('[r]\ndescription = "empty"\n', "r: no parameters"),
        ('[r]\n"human.kf" = 3\n', "r.human.kf: must be a table"),
        ("[r\nlow = 1\n", "malformed TOML"),
    ],
)
def test_bad_ranges_file_names_file_range_and_key(tmp_path, body, message):
    path = write(tmp_path, body)
    with pytest.raises(CompdesignError) as err:
        load_ranges(f"{path}:r", SWEEPABLE)
    text = str(err.value)
    assert str(path) in text and message in text
    assert "\n" not in text


def test_unknown_range_and_missing_file(tmp_path):
    with pytest.raises(CompdesignError, match="no range 'nope' .known: thesis-neighbourhood, literature"):
        load_ranges("nope", SWEEPABLE)
    with pytest.raises(CompdesignError, match="missing.toml: file not found"):
        load_ranges(f"{tmp_path / 'missing.toml'}:x", SWEEPABLE)


# --------------------------------------------------------------------------- sample tables
def space(method="sobol", samples=64, seed=3, parameters=None):
    parameters = parameters or load_ranges("literature", SWEEPABLE).parameters
    return SampleSpace("literature", parameters, method, samples, seed)


@pytest.mark.parametrize("method", ["sobol", "lhs"])
def test_sample_table_is_a_pure_function_of_its_definition(method):
    a, b = space(method).table(), space(method).table()
    assert list(a) == [f"human.{k}" for k in HUMAN]
    assert all(np.array_equal(a[k], b[k]) for k in a)
    c = space(method, seed=4).table()
    assert not np.array_equal(a["human.kf"], c["human.kf"])


def test_sobol_rows_are_a_prefix_of_the_sequence():
    """More samples extend the table: the first rows do not change (a Sobol prefix)."""
    short, long = space(samples=100).table(), space(samples=1000).table()
    assert all(np.array_equal(short[k], long[k][:100]) for k in short)


@pytest.mark.parametrize(("dim", "count", "seed"), [(5, 10_000, 1), (1, 7, 0), (3, 4096, 3), (12, 1000, 42), (2, 1, 5)])
def test_sobol_points_are_scipys_bit_for_bit(dim, count, seed):
    """compdesign.model.sampling.sobol draws scipy.stats.qmc.Sobol's scrambled points without importing it."""
    import math

    from scipy.stats import qmc

    from compdesign.model.sampling import sobol

    engine = qmc.Sobol(dim, scramble=True, seed=np.random.default_rng(seed))
    expected = engine.random_base2(max(0, math.ceil(math.log2(count))))[:count]
    assert np.array_equal(sobol(count, dim, seed), expected)


def test_sobol_table_does_not_import_scipy_stats():
    import subprocess
    import sys

    code = (
        "import sys; from compdesign.model.ranges import SampleSpace, ParameterRange; "
        "SampleSpace('r', (ParameterRange('human.kf', 20.0, 90.0),), 'sobol', 100, 1).table(); "
        "print('scipy.stats' in sys.modules)"
    )
    assert (
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
        == "False"
    )


def test_latin_hypercube_fills_every_stratum_once_in_log_space():
    n = 50
    table = space("lhs", samples=n).table()
    for p in load_ranges("literature", SWEEPABLE).parameters:
        u = (np.log(table[p.key]) - np.log(p.low)) / (np.log(p.high) - np.log(p.low))
        assert sorted(np.floor(u * n).astype(int)) == list(range(n))


@settings(max_examples=40, deadline=None)
@given(
    low=st.floats(1e-3, 1e3),
    ratio=st.floats(1.01, 1e4),
    seed=st.integers(0, 2**31),
    samples=st.integers(1, 300),
    uniform=st.booleans(),
)
def test_samples_stay_in_range(low, ratio, seed, samples, uniform):
    p = ParameterRange("human.kf", low, low * ratio, "uniform" if uniform else "log-uniform")
    values = SampleSpace("r", (p,), "sobol", samples, seed).table()["human.kf"]
    assert values.shape == (samples,)
    assert np.all((values >= p.low) & (values <= p.high))


def test_log_uniform_is_uniform_in_the_logarithm():
    p = ParameterRange("human.kf", 20.0, 1100.0)
    x = np.log(SampleSpace("r", (p,), "sobol", 4096, 0).table()["human.kf"])
    edges = np.linspace(np.log(p.low), np.log(p.high), 9)
    counts, _ = np.histogram(x, edges)
    assert np.all(np.abs(counts - 512) <= 2)  # a scrambled Sobol sequence is balanced


def test_grid_spacing_order_and_ends():
    kf, n_kf = parse_grid("human.kf=20:1000:8", SWEEPABLE)
    ze, n_ze = parse_grid("environment.Ze=50:400:3:lin", SWEEPABLE)
    ki, _ = parse_grid("force_control.Ki=0:50:6", SWEEPABLE)
    assert (kf.distribution, ze.distribution, ki.distribution) == ("log-uniform", "uniform", "uniform")
    grid = SampleSpace.grid([(kf, n_kf), (ze, n_ze)])
    table = grid.table()
    assert grid.rows == 24 and table["human.kf"].shape == (24,)
    assert np.array_equal(table["human.kf"][::3], np.geomspace(20, 1000, 8))  # first varies slowest
    assert np.array_equal(table["environment.Ze"][:3], [50.0, 225.0, 400.0])
    assert table["human.kf"][0] == 20.0 and table["human.kf"][-1] == 1000.0
    assert np.allclose(np.diff(np.log(np.unique(table["human.kf"]))), np.log(50) / 7)


@pytest.mark.parametrize(
    "text, message",
    [
        ("human.kf=20:1000", "expected KEY=LOW:HIGH:N"),
        ("human.kf", "expected KEY=LOW:HIGH:N"),
        ("human.kf=a:1000:8", "expected KEY=LOW:HIGH:N"),
        ("human.kf=20:1000:1", "needs N >= 2"),
        ("human.kf=20:1000:8:cubic", "unknown spacing 'cubic'"),
        ("human.kf=1000:20:8", "needs low < high"),
        ("force_control.Ki=0:50:4:log", "a log-uniform range needs low > 0"),
        ("human.kq=1:2:3", "human.kq cannot be swept"),
    ],
)
def test_bad_grid(text, message):
    with pytest.raises(CompdesignError) as err:
        parse_grid(text, SWEEPABLE)
    assert f"--grid {text}" in str(err.value) and message in str(err.value)


def test_a_key_swept_twice_is_refused():
    kf = parse_grid("human.kf=20:1000:3", SWEEPABLE)
    with pytest.raises(CompdesignError, match="human.kf: swept twice"):
        SampleSpace.grid([kf, kf])
