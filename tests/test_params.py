import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdea
from jaxdea import ParameterError, RecordError, TubeParams


def test_table1_defaults():
    p = TubeParams()
    assert float(p.K1) == 854.34 and float(p.C2) == -26.09e3
    assert p.n_branches == 4 and float(p.eta[3]) == 1.18
    assert float(p.rho_s) == 1.50 and float(p.rho_p) == 55.39e12
    g = jaxdea.Geometry()
    assert float(g.n_layers) == 10.0
    assert float(g.volume) == pytest.approx(2 * np.pi * 0.0145 * 1e-3 * 2 * 0.0235, rel=1e-15)


def test_yeoh_reparameterisation_round_trip():
    p = TubeParams()
    Ca, Cb, Cg = jaxdea.yeoh_to_abc(p.C1, p.C2, p.C3)
    assert float(Ca) > 0 and float(Cb) > 0 and float(Cg) > 0
    C1, C2, C3 = jaxdea.abc_to_yeoh(Ca, Cb, Cg)
    np.testing.assert_allclose([C1, C2, C3], [p.C1, p.C2, p.C3], rtol=1e-13)
    # W = I[(Ca I - Cb)^2 + Cg] > 0 for every I > 0
    I = jnp.linspace(1e-6, 5.0, 100)
    W = p.C1 * I + p.C2 * I**2 + p.C3 * I**3
    np.testing.assert_allclose(W, I * ((Ca * I - Cb) ** 2 + Cg), rtol=1e-12)
    assert bool(jnp.all(W > 0))


def test_log_transform_round_trip():
    p = TubeParams()
    q = jaxdea.from_log(jaxdea.to_log(p))
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q)):
        np.testing.assert_allclose(a, b, rtol=1e-12)


def test_log_transform_refuses_non_yeoh():
    with pytest.raises(ParameterError, match="C_beta"):
        jaxdea.to_log(TubeParams(C2=+1e3))


@pytest.mark.parametrize("n", [0, 1, 2, 4])
def test_any_number_of_branches(n):
    p = TubeParams(k=np.ones(n) * 1e3, eta=np.ones(n) * 1e2)
    tube = jaxdea.Tube(p)
    assert tube.n_state == n + 3
    x = tube.state(0.004, 0.0, jnp.zeros(n), 1e-5)
    assert tube.vector_field(x, 1e4, 1e3).shape == (n + 3,)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"m": -1e-3}, "Geometry.m"), ({"r0": 0.0}, "Geometry.r0")],
)
def test_bad_geometry(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        jaxdea.Geometry(**kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"eps_r": -2.0}, "eps_r"), ({"k": (1.0, -1.0), "eta": (1.0, 1.0)}, "TubeParams.k"),
     ({"k": (1.0,), "eta": (1.0, 2.0)}, "creep branches"), ({"K1": float("nan")}, "not finite")],
)
def test_bad_params(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        TubeParams(**kwargs)


def test_json_round_trip(tmp_path):
    p = TubeParams(K1=900.123456789, k=(1.0, 2.0), eta=(3.0, 4.0))
    path = tmp_path / "p.json"
    jaxdea.save_params(path, p, extra={"loss": 1.5})
    data = json.loads(path.read_text())
    assert set(data) == {"K1", "C1", "C2", "C3", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p", "loss"}
    q = jaxdea.load_params(path)
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(jaxdea.OverwriteError):
        jaxdea.save_params(path, p)
    assert json.loads(path.read_text())["loss"] == 1.5  # untouched


@pytest.mark.parametrize(
    "text, match",
    [("{", "not valid JSON"), ('{"K1": 1}', "lacks key"), ("[1, 2]", "JSON object")],
)
def test_bad_parameter_files(tmp_path, text, match):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(RecordError, match=match):
        jaxdea.load_params(path)


def test_bad_parameter_value_in_file(tmp_path):
    data = jaxdea._params.params_to_dict(TubeParams())
    data["eta0"] = -1.0
    path = tmp_path / "neg.json"
    path.write_text(json.dumps(data))
    with pytest.raises(RecordError, match="eta0"):
        jaxdea.load_params(path)


def test_a_misspelt_key_is_refused_with_a_suggestion_and_extras_are_kept(tmp_path):
    from jaxdea._params import params_to_dict

    data = params_to_dict(TubeParams())
    good = tmp_path / "good.json"
    good.write_text(json.dumps({**data, "identification": {"records": ["a.csv"]}}))
    assert float(jaxdea.load_params(good).eps_r) == float(TubeParams().eps_r)  # extra keys are kept aside
    for wrong, right in (("Eps_r", "eps_r"), ("rho-s", "rho_s"), ("ETA0", "eta0")):
        bad = tmp_path / f"{wrong}.json"
        bad.write_text(json.dumps({**data, wrong: 3.0}))
        with pytest.raises(RecordError, match=f"key '{wrong}' is not a parameter; did you mean '{right}'"):
            jaxdea.load_params(bad)


def test_an_empty_params_path_is_an_error_not_table1(tmp_path, capsys):
    from jaxdea.cli import main

    assert main(["simulate", "--params", "", "--duration", "0.1s", "--out", str(tmp_path / "r.csv")]) == 2
    assert "an empty name" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
