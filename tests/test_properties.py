"""Property-based: random configs, valid and invalid, through the CLI (in-process)."""

import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from taichi_swarm import cli  # noqa: E402


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if not (isinstance(v, float) and math.isinf(v)) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return '"' + v + '"'
    return "[" + ", ".join(toml_value(x) for x in v) + "]"


def to_toml(d):
    top = [f"{k} = {toml_value(v)}" for k, v in d.items() if not isinstance(v, (dict, tuple))]
    out = "\n".join(top) + "\n"
    for k, v in d.items():
        if isinstance(v, dict):
            out += f"\n[{k}]\n" + "".join(f"{a} = {toml_value(b)}\n" for a, b in v.items())
    for f in d.get("faults", ()):
        out += "\n[[faults]]\n" + "".join(f"{a} = {toml_value(b)}\n" for a, b in f.items())
    return out


good_n = st.integers(1, 40)
bad = st.sampled_from([0, -3, 2.5, "x", True])


@st.composite
def configs(draw):
    """(config dict, expected valid?)"""
    valid = True
    d = {"formation": {"max_steps": draw(st.integers(1, 25))},
         "consensus": {"max_steps": draw(st.integers(0, 15))},
         "migration": {"duration": draw(st.sampled_from([0.0, 0.1]))},
         "output": {"log_every": draw(st.integers(1, 5))}}
    if draw(st.integers(0, 7)) != 0:
        d["n"] = draw(good_n)
    else:
        d["n"] = draw(bad)
        valid = False
    n = d["n"] if valid else 27
    d["N0"] = draw(st.integers(1, 4))
    if draw(st.integers(0, 9)) == 0:
        d["N0"] = 0
        valid = False
    model = {}
    kind = draw(st.integers(0, 19))
    if kind == 0:
        model["dt"] = draw(st.sampled_from([0.0, -0.01, "fast"]))
        valid = False
    else:
        model["dt"] = draw(st.sampled_from([0.005, 0.01, 0.02]))
    if kind == 1:
        model["r"] = draw(st.sampled_from([[], [2.0, -1.0], [0.0]]))
        valid = False
    else:
        model["r"] = draw(st.lists(st.floats(0.5, 8.0), min_size=1, max_size=3))
    if kind == 2:
        model["k1"] = -1.0
        valid = False
    else:
        model["k1"] = draw(st.floats(0.5, 5.0))
    if kind == 3:
        model["zetta"] = 1.0               # a typo: unknown key
        valid = False
    d["model"] = model
    dt = model["dt"] if isinstance(model["dt"], float) and model["dt"] > 0 else 0.02
    steps = d["formation"]["max_steps"] + d["consensus"]["max_steps"] + \
        int(round(d["migration"]["duration"] / dt))
    if kind == 4:
        d["consensus"]["schedule"] = "random"
        valid = False
    else:
        d["consensus"]["schedule"] = draw(st.sampled_from(["sequential", "concurrent"]))
    if draw(st.integers(0, 3)) == 0:
        fstep = draw(st.integers(1, steps + 5))
        count = draw(st.integers(1, n + 2))
        d["faults"] = ({"step": fstep, "action": draw(st.sampled_from(["remove", "freeze"])),
                        "count": count},)
        if fstep > steps or count >= n:
            valid = False
    return d, valid


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(configs())
def test_random_configs(tmp_path_factory, capsys, backend, case):
    d, valid = case
    root = tmp_path_factory.mktemp("cfg")
    path = root / "c.toml"
    path.write_text(to_toml(d))
    out = root / "run"
    code = cli.main(["run", str(path), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    if valid:
        assert code == 0, err
        with np.load(out / "state_final.npz") as z:
            assert np.all(np.isfinite(z["x"])) and np.all(np.isfinite(z["v"]))
    else:
        assert code == 2, (d, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert not out.exists()
