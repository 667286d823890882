"""n-step TD targets and errors (eq. 6 of the paper), as one pure vectorised function.

Vocabulary: for a step t of a segment, ``bootstrap[t]`` is the value of the state *after* step t:
V(s_{t+1}) for an ordinary step, V(final_obs) when the episode was *truncated* at t (a time limit:
the future still has value), ignored when it *terminated* at t (goal, collision: no future), and
V(last_obs) at the segment's last step. :func:`bootstrap_from_values` builds it from one value
pass over a segment.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def n_step_td(rewards: Tensor, values: Tensor, bootstrap: Tensor, terminated: Tensor, truncated: Tensor,
              gamma: float, n: int) -> tuple[Tensor, Tensor]:
    r"""n-step TD targets G_t and errors delta_t = G_t - V(s_t) (eq. 6).

    .. math::
        \delta_t = \sum_{j=t}^{t+m-1} \gamma^{j-t} r_j + [\text{boot}]\,\gamma^{m} V(s_{t+m}) - V(s_t)

    where m <= n is cut short by the first episode end or the end of the segment:

    * terminated at j: the sum stops after r_j and nothing is bootstrapped (m = j - t + 1);
    * truncated at j: the sum stops after r_j and V(final_obs) = ``bootstrap[j]`` is added;
    * the segment ends (j = T - 1) or m reaches n: ``bootstrap[j]`` is added (V(last_obs) at the
      segment's end, V(s_{t+n}) inside it). With n larger than the remaining steps this is the
      (T - t)-step return.

    Shape contract: ``rewards, values, bootstrap, terminated, truncated`` are all ``(T, *B)``
    (time-major; ``*B`` any batch shape, e.g. ``(E,)`` envs). ``terminated``/``truncated`` are bool
    and never both true at a step. ``bootstrap`` entries at terminated steps are ignored (they may
    be anything, even NaN). Returns ``(targets, deltas)``, both ``(T, *B)`` in the dtype of
    ``values``. Gradients flow into ``values`` and ``bootstrap``; detach them as needed (the
    critic's semi-gradient detaches ``targets``).

    Args:
        rewards: r_t.
        values: V(s_t).
        bootstrap: value of the state after step t (see module docstring).
        terminated: episode terminated at step t.
        truncated: episode truncated at step t.
        gamma: discount factor in [0, 1].
        n: number of steps (>= 1).

    Raises:
        ValueError: shapes differ, n < 1 or gamma outside [0, 1].
    """
    shape = rewards.shape
    for name, x in (("values", values), ("bootstrap", bootstrap), ("terminated", terminated),
                    ("truncated", truncated)):
        if x.shape != shape:
            raise ValueError(f"n_step_td: {name} has shape {tuple(x.shape)}, expected {tuple(shape)} like rewards")
    if n < 1:
        raise ValueError(f"n_step_td: n = {n}, expected n >= 1")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"n_step_td: gamma = {gamma}, expected 0 <= gamma <= 1")
    T = shape[0]
    dtype = values.dtype
    r = rewards.to(dtype)
    term = terminated.to(torch.bool)
    trunc = truncated.to(torch.bool)
    zero = torch.zeros((), dtype=dtype, device=values.device)
    targets = torch.zeros_like(values)
    alive = torch.ones(shape, dtype=torch.bool, device=values.device)
    disc = 1.0
    for k in range(min(n, T)):
        m = T - k  # start indices t with t + k inside the segment
        a = alive[:m]
        is_last = torch.zeros((m,) + tuple(shape[1:]), dtype=torch.bool, device=values.device)
        is_last[m - 1] = True
        end = term[k:] | trunc[k:] | is_last | (k == n - 1)
        add = torch.where(a, disc * r[k:], zero)
        add = add + torch.where(a & end & ~term[k:], (disc * gamma) * bootstrap[k:].to(dtype), zero)
        targets = targets + torch.cat([add, torch.zeros((k,) + tuple(shape[1:]), dtype=dtype,
                                                        device=values.device)], 0)
        alive = torch.cat([a & ~end, torch.zeros((k,) + tuple(shape[1:]), dtype=torch.bool,
                                                 device=values.device)], 0)
        disc *= gamma
    return targets, targets - values


def bootstrap_from_values(step_values: Tensor, last_values: Tensor, final_values: Tensor,
                          final_index: Tensor) -> Tensor:
    """The ``bootstrap`` input of :func:`n_step_td` from one value pass over a segment.

    Args:
        step_values: V(obs[t]) of shape ``(T, E)``.
        last_values: V(last_obs) of shape ``(E,)``.
        final_values: V(final_obs) of shape ``(F,)`` for the F episode ends inside the segment.
        final_index: flat indices ``t * E + e`` (long, ``(F,)``) of those ends.

    Returns:
        ``(T, E)``: V(obs[t+1]), V(last_obs) at t = T - 1, V(final_obs) where an episode ended at t
        (the reset observation obs[t+1] belongs to the next episode and is never used there).
    """
    T, E = step_values.shape
    boot = torch.cat([step_values[1:], last_values.reshape(1, E)], 0).reshape(-1)
    if final_index.numel():
        boot = boot.index_copy(0, final_index, final_values)
    return boot.reshape(T, E)


def gae(rewards: Tensor, values: Tensor, bootstrap: Tensor, terminated: Tensor, truncated: Tensor,
        gamma: float, lam: float) -> tuple[Tensor, Tensor]:
    r"""GAE(lambda) targets (lambda-returns) and advantages; an option beside eq. 6.

    .. math::
        \delta^1_t = r_t + \gamma [\neg \text{term}_t] \text{boot}_t - V(s_t), \qquad
        A_t = \delta^1_t + \gamma \lambda [\neg \text{done}_t] A_{t+1}, \qquad G^\lambda_t = A_t + V(s_t)

    with done = terminated or truncated (advantages never run across an episode boundary) and
    A_T = 0 after the segment's last step (its ``bootstrap`` is V(last_obs)). lambda = 0 gives the
    one-step TD error, lambda = 1 the segment's Monte-Carlo return bootstrapped at its end --
    the n-step error of :func:`n_step_td` with n = 1 and n >= T respectively. The shape contract
    and the ``bootstrap`` convention are :func:`n_step_td`'s. Returns ``(targets, advantages)``.

    Raises:
        ValueError: shapes differ or gamma, lam outside [0, 1].
    """
    shape = rewards.shape
    for name, x in (("values", values), ("bootstrap", bootstrap), ("terminated", terminated),
                    ("truncated", truncated)):
        if x.shape != shape:
            raise ValueError(f"gae: {name} has shape {tuple(x.shape)}, expected {tuple(shape)} like rewards")
    if not (0.0 <= gamma <= 1.0 and 0.0 <= lam <= 1.0):
        raise ValueError(f"gae: gamma = {gamma}, lam = {lam}, expected both in [0, 1]")
    dtype = values.dtype
    term = terminated.to(torch.bool)
    done = term | truncated.to(torch.bool)
    boot = torch.where(term, torch.zeros((), dtype=dtype, device=values.device), bootstrap.to(dtype))
    delta = rewards.to(dtype) + gamma * boot - values
    carry = (gamma * lam) * (~done).to(dtype)
    if not (delta.requires_grad or carry.requires_grad) and delta.device.type == "cpu":
        # the same float operations in the same order on numpy rows: about 10x fewer per-step
        # overheads than torch's for the usual detached inputs (the targets of td_errors)
        d, c = delta.numpy(), carry.numpy()
        out = np.empty_like(d)
        acc = np.zeros_like(d[0])
        for t in range(shape[0] - 1, -1, -1):
            acc = d[t] + c[t] * acc
            out[t] = acc
        adv = torch.from_numpy(out)
        return adv + values, adv
    nxt = torch.zeros_like(values[0])
    rows = []
    for t in range(shape[0] - 1, -1, -1):
        nxt = delta[t] + carry[t] * nxt
        rows.append(nxt)
    adv = torch.stack(rows[::-1], 0)
    return adv + values, adv
