"""n-step TD targets and errors (eq. 6) against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from adaptdrive.learn.td import bootstrap_from_values, n_step_td

G = 0.5


def col(*xs: float) -> torch.Tensor:
    return torch.tensor(xs, dtype=torch.float64).reshape(-1, 1)


def flags(T: int, *idx: int) -> torch.Tensor:
    f = torch.zeros(T, 1, dtype=torch.bool)
    for i in idx:
        f[i] = True
    return f


def reference(r, v, boot, term, trunc, gamma, n):
    """Plain per-step loop of eq. 6 (independent of the vectorised implementation)."""
    T = len(r)
    out = []
    for t in range(T):
        g, j = 0.0, t
        while True:
            g += gamma ** (j - t) * r[j]
            if term[j]:
                break
            if trunc[j] or j == T - 1 or j - t + 1 == n:
                g += gamma ** (j - t + 1) * boot[j]
                break
            j += 1
        out.append(g)
    return np.array(out), np.array(out) - np.array(v)


def test_plain_two_step_bootstraps_inside_and_at_segment_end() -> None:
    r, v, boot = col(1, 2, 3, 4), col(10, 20, 30, 40), col(20, 30, 40, 50)
    tg, d = n_step_td(r, v, boot, flags(4), flags(4), G, 2)
    # t=0: 1 + .5*2 + .25*V(s2)=30 ; t=3: 4 + .5*V(last)=50 (n larger than what remains)
    expect = [1 + 0.5 * 2 + 0.25 * 30, 2 + 0.5 * 3 + 0.25 * 40, 3 + 0.5 * 4 + 0.25 * 50, 4 + 0.5 * 50]
    assert tg[:, 0].tolist() == pytest.approx(expect)
    assert d[:, 0].tolist() == pytest.approx([e - x for e, x in zip(expect, [10, 20, 30, 40], strict=False)])


def test_termination_cuts_the_sum_and_never_bootstraps() -> None:
    r, v = col(1, 1, 1, 1), col(0, 0, 0, 0)
    boot = col(7, float("nan"), 7, 9)  # bootstrap at the terminal step is garbage and must be ignored
    tg, _ = n_step_td(r, v, boot, flags(4, 1), flags(4), G, 3)
    assert tg[:, 0].tolist() == pytest.approx([1 + 0.5, 1.0, 1 + 0.5 + 0.25 * 9, 1 + 0.5 * 9])
    assert torch.isfinite(tg).all()


def test_truncation_bootstraps_from_final_obs_value() -> None:
    r, v = col(1, 1, 1, 1), col(0, 0, 0, 0)
    boot = col(5, 100, 5, 6)  # 100 = V(final_obs) of the episode truncated at t=1
    tg, _ = n_step_td(r, v, boot, flags(4), flags(4, 1), G, 3)
    assert tg[:, 0].tolist() == pytest.approx([1 + 0.5 + 0.25 * 100, 1 + 0.5 * 100,
                                               1 + 0.5 + 0.25 * 6, 1 + 0.5 * 6])


def test_one_step_is_td0_and_gamma_zero_is_reward() -> None:
    r, v, boot = col(1, 2, 3), col(0.5, 0.5, 0.5), col(4, 5, 6)
    tg, d = n_step_td(r, v, boot, flags(3, 1), flags(3), 0.9, 1)
    assert tg[:, 0].tolist() == pytest.approx([1 + 0.9 * 4, 2, 3 + 0.9 * 6])
    tg0, _ = n_step_td(r, v, boot, flags(3), flags(3), 0.0, 5)
    assert tg0[:, 0].tolist() == pytest.approx([1, 2, 3])


@pytest.mark.parametrize("n", [1, 2, 3, 7, 50])
def test_matches_loop_reference_on_random_batches(n: int) -> None:
    rng = np.random.default_rng(n)
    T, E = 13, 4
    r, v, boot = (rng.normal(size=(T, E)) for _ in range(3))
    ends = rng.random((T, E)) < 0.25
    term = ends & (rng.random((T, E)) < 0.5)
    trunc = ends & ~term
    tg, d = n_step_td(torch.tensor(r), torch.tensor(v), torch.tensor(boot), torch.tensor(term),
                      torch.tensor(trunc), 0.9, n)
    for e in range(E):
        rt, rd = reference(r[:, e], v[:, e], boot[:, e], term[:, e], trunc[:, e], 0.9, n)
        np.testing.assert_allclose(tg[:, e].numpy(), rt, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(d[:, e].numpy(), rd, rtol=1e-12, atol=1e-12)


def test_gradient_flows_into_values_only_through_minus_v() -> None:
    r, boot = col(1, 1), col(2, 3)
    v = col(0.0, 0.0).requires_grad_(True)
    _, d = n_step_td(r, v, boot, flags(2), flags(2), G, 2)
    d.sum().backward()
    assert v.grad[:, 0].tolist() == [-1.0, -1.0]


def test_bootstrap_from_values_uses_next_last_and_final() -> None:
    step = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])  # (T=3, E=2)
    last = torch.tensor([7.0, 8.0])
    final = torch.tensor([-1.0])
    idx = torch.tensor([0 * 2 + 1])  # env 1 ended at t=0
    boot = bootstrap_from_values(step, last, final, idx)
    assert boot.tolist() == [[3.0, -1.0], [5.0, 6.0], [7.0, 8.0]]


def test_shape_and_argument_errors() -> None:
    r = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="values has shape"):
        n_step_td(r, torch.zeros(3), r, r.bool(), r.bool(), 0.9, 2)
    with pytest.raises(ValueError, match="n >= 1"):
        n_step_td(r, r, r, r.bool(), r.bool(), 0.9, 0)
    with pytest.raises(ValueError, match="gamma"):
        n_step_td(r, r, r, r.bool(), r.bool(), 1.5, 2)
