"""Observed order and Richardson extrapolation against f(h) = f0 + C h^p."""

import pytest

from memwing.richardson import richardson


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0])
@pytest.mark.parametrize("h", [(1 / 64, 1 / 48, 1 / 40), (0.1, 0.2, 0.4), (0.3, 0.2, 0.1)])
def test_exact_power_law_is_recovered(p, h):
    f = [1.25 + 0.8 * x**p for x in h]
    e = richardson(h, f)
    assert e.order == pytest.approx(p, rel=1e-9)
    assert e.extrapolated == pytest.approx(1.25, rel=1e-9)
    assert not e.oscillatory
    f1 = 1.25 + 0.8 * min(h) ** p
    assert e.gci_fine == pytest.approx(1.25 * (f1 - 1.25) / f1, rel=1e-9)   # exact error times 1.25


def test_oscillatory_and_degenerate_inputs():
    assert richardson((0.1, 0.2, 0.4), (1.0, 1.1, 1.05)).oscillatory
    with pytest.raises(ValueError, match="same value"):
        richardson((0.1, 0.2, 0.4), (1.0, 1.0, 1.1))
    with pytest.raises(ValueError, match="distinct"):
        richardson((0.1, 0.1, 0.4), (1.0, 1.1, 1.2))


def test_a_study_flags_an_order_far_below_the_methods():
    """Three meshes outside the asymptotic range (order 0.006): the study says its
    extrapolation means little instead of printing it bare."""
    from orchestrator.study import analyse

    rows = [{"mesh": m, "CL": 1.0 + d, "CDi": 0.1 + d, "CM_le": -0.16 + 1e-3 * k, "converged": True}
            for k, (m, d) in enumerate([("4x4", 0.02), ("8x8", 0.01), ("16x16", 0.005)])]
    rows[2]["CM_le"] = rows[1]["CM_le"] + 0.996 * (rows[1]["CM_le"] - rows[0]["CM_le"])
    notes = analyse(rows)["notes"]
    assert any(n.startswith("CM_le: observed order") and "unreliable" in n for n in notes)
    assert not any(n.startswith("CL:") for n in notes)          # order 1: nothing to say
