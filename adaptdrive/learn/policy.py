"""CNN policy pi_theta and CNN value V_phi (the paper's "NN controller"), as functional parameters.

The networks are torch modules used only as *templates*: their parameters live in plain
``dict[str, Tensor]`` (theta for the policy, phi for the value) and every forward pass is a function
of such a dict (:func:`torch.func.functional_call` for the CNN; the MLP's own ops written out, the
same values bit for bit), so an adapted parameter set theta'_i = theta + alpha g (eq. 8) is just
another dict whose tensors stay in the autograd graph of theta -- no deep copy of a module.

Policy: a diagonal Gaussian over (steering, throttle/brake). Its mean is ``tanh``-bounded to
[-1, 1] and its log standard deviation is a state-independent parameter (clamped below at
``ModelConfig.min_log_std``). Actions are sampled from the *unsquashed* Gaussian and the sampler
clips them to [-1, 1] before the env sees them; ``Segment.actions`` keeps the raw sample, so
``log pi(a|s)`` is the exact Gaussian log-density of what was sampled (no tanh Jacobian needed).

Architecture (both networks): conv layers ``ModelConfig.channels`` (kernel 5 for the first layer,
3 after, stride 2, 'same'-style padding, ReLU), a fully connected layer of ``ModelConfig.hidden``
units (ReLU), then a linear head (policy: ``mu`` and ``log_std``; value: ``v``). The *head* --
the parameters the head-only (ANIL) variant adapts -- is :attr:`Networks.head_keys`
(``mu.weight, mu.bias, log_std``) and :attr:`Networks.value_head_keys` (``v.weight, v.bias``).

With ``ModelConfig.shared_encoder`` the value network has no encoder of its own: it reads the
policy encoder's features (from theta, *detached*, so the encoder is trained by the policy
objective only) and phi holds only the value MLP; pass ``theta`` to :func:`values` then.

Observations are ``(B, C, H, W)`` uint8 rasters scaled by 1/255 (CNN encoder), or ``(B, D)``
float state vectors taken as they are (MLP encoder, ``ModelConfig.mlp_hidden``, tanh).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.func import functional_call
from torch.nn import functional as F

from adaptdrive.config import ModelConfig
from adaptdrive.errors import ConfigError
from adaptdrive.sampling.base import ActFn

Params = dict[str, Tensor]


class ConvEncoder(nn.Module):
    """Conv stack (kernel 5 then 3, stride 2, ReLU) and a fully connected layer."""

    def __init__(self, obs_shape: tuple[int, ...], channels: Sequence[int], hidden: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = obs_shape[0]
        for i, c in enumerate(channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2), nn.ReLU()]
            c_in = c
        self.conv = nn.Sequential(*layers)
        with torch.no_grad():
            flat = int(self.conv(torch.zeros(1, *obs_shape)).numel())
        self.fc = nn.Linear(flat, hidden)
        self.out_features = hidden

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.fc(self.conv(x).flatten(1)))


class MLPEncoder(nn.Module):
    """Fully connected layers (tanh) on a state vector: ``ModelConfig.mlp_hidden`` units each."""

    def __init__(self, obs_shape: tuple[int, ...], hidden: Sequence[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d_in = int(obs_shape[0])
        for h in hidden:
            layers += [nn.Linear(d_in, int(h)), nn.Tanh()]
            d_in = int(h)
        self.net = nn.Sequential(*layers)
        self.out_features = d_in

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def make_encoder(obs_shape: tuple[int, ...], model: ModelConfig) -> nn.Module:
    """The encoder for an observation shape: CNN for (C, H, W) rasters, MLP for (D,) state vectors."""
    if len(obs_shape) == 1:
        return MLPEncoder(obs_shape, model.mlp_hidden)
    return ConvEncoder(obs_shape, model.channels, model.hidden)


class PolicyNet(nn.Module):
    """Encoder, mean head ``mu`` (tanh-bounded) and state-independent ``log_std``."""

    def __init__(self, obs_shape: tuple[int, ...], model: ModelConfig, action_dim: int) -> None:
        super().__init__()
        self.encoder = make_encoder(obs_shape, model)
        self.mu = nn.Linear(self.encoder.out_features, action_dim)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(model.init_log_std)))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return torch.tanh(self.mu(self.encoder(x))), self.log_std


class ValueNet(nn.Module):
    """Encoder (absent with a shared encoder: it then takes features) and scalar head ``v``."""

    def __init__(self, obs_shape: tuple[int, ...], model: ModelConfig) -> None:
        super().__init__()
        self.shared = model.shared_encoder
        if self.shared:
            width = int(model.mlp_hidden[-1]) if len(obs_shape) == 1 else model.hidden
            self.fc = nn.Linear(width, width)
        else:
            self.encoder = make_encoder(obs_shape, model)
            width = self.encoder.out_features
        self.v = nn.Linear(width, 1)

    def forward(self, x: Tensor) -> Tensor:
        h = torch.relu(self.fc(x)) if self.shared else self.encoder(x)
        return self.v(h).squeeze(-1)


@dataclass
class Networks:
    """Module templates plus what is needed to build and use functional parameters.

    Build it with :func:`build_networks`; get fresh parameters with :meth:`init_params`.
    """

    obs_shape: tuple[int, ...]
    model: ModelConfig
    action_dim: int
    device: torch.device
    dtype: torch.dtype
    seed: int
    policy: PolicyNet
    value: ValueNet
    head_keys: tuple[str, ...] = ("mu.weight", "mu.bias", "log_std")
    value_head_keys: tuple[str, ...] = ("v.weight", "v.bias")
    #: the policy's action offsets (``adapt.params: bias``): the bias of the mean head
    bias_keys: tuple[str, ...] = ("mu.bias",)
    policy_keys: tuple[str, ...] = field(default_factory=tuple)
    value_keys: tuple[str, ...] = field(default_factory=tuple)

    def init_params(self, seed: int | None = None) -> tuple[Params, Params]:
        """Fresh leaf tensors (requires_grad) for the policy theta and the value phi.

        Args:
            seed: initialisation seed (default: the seed given to :func:`build_networks`). The
                global torch RNG is left untouched.

        Returns:
            ``(theta, phi)``.
        """
        s = self.seed if seed is None else int(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(s)
            pol = PolicyNet(self.obs_shape, self.model, self.action_dim)
            val = ValueNet(self.obs_shape, self.model)
            with torch.no_grad():
                pol.mu.weight.mul_(0.01)  # near-zero initial mean, as is usual for Gaussian policies
                pol.mu.bias.zero_()
        theta = {k: v.detach().to(self.device, self.dtype).clone().requires_grad_(True)
                 for k, v in pol.named_parameters()}
        phi = {k: v.detach().to(self.device, self.dtype).clone().requires_grad_(True)
               for k, v in val.named_parameters()}
        return theta, phi

    def replica(self) -> "Networks":
        """The same networks with module templates of their own.

        ``functional_call`` swaps the parameters into the template module for the length of a call,
        so two threads must not share a template: each thread that runs forward passes at the same
        time as another uses its own replica (:func:`adaptdrive.learn.meta.outer_backward`).
        """
        return dataclasses.replace(self, policy=copy.deepcopy(self.policy), value=copy.deepcopy(self.value))

    def to_input(self, obs: np.ndarray | Tensor) -> Tensor:
        """uint8 ``(B, C, H, W)`` observations as a float tensor in [0, 1] on the device."""
        return float_input(obs, self.dtype, self.device)


def float_input(obs: np.ndarray | Tensor, dtype: torch.dtype = torch.float32,
                device: str | torch.device = "cpu") -> Tensor:
    """Observations as the networks take them: uint8 rasters scaled to [0, 1], state vectors as they are."""
    x = torch.as_tensor(obs, device=device)
    if x.dtype == torch.uint8:
        return x.to(dtype) / 255.0
    return x.to(dtype)


def build_networks(obs_shape: tuple[int, ...], model: ModelConfig, action_dim: int = 2,
                   device: str | torch.device = "cpu", seed: int = 0,
                   dtype: torch.dtype = torch.float32) -> Networks:
    """Build the policy and value templates for observations of ``obs_shape``.

    A (C, H, W) raster gets the CNN encoder, a (D,) state vector the MLP encoder
    (``ModelConfig.mlp_hidden``); heads, parameters and every function below are the same.

    Args:
        obs_shape: observation shape, (C, H, W) or (D,).
        model: architecture (:class:`~adaptdrive.config.ModelConfig`).
        action_dim: action dimensions (2: steering, throttle/brake).
        device: 'cpu' (default) or a CUDA device.
        seed: default seed of :meth:`Networks.init_params`.
        dtype: parameter dtype (float64 for gradient checks).

    Raises:
        ConfigError: an empty channel list or an observation too small for the conv stack.
    """
    if len(obs_shape) not in (1, 3) or min(obs_shape) < 1:
        raise ConfigError("obs_shape", obs_shape, "must be (C, H, W) (top-down) or (D,) (state) with positive sizes")
    if len(obs_shape) == 1 and (not model.mlp_hidden or min(model.mlp_hidden) < 1):
        raise ConfigError("model.mlp_hidden", model.mlp_hidden, "must list at least one positive layer width")
    if len(obs_shape) == 3 and (not model.channels or min(model.channels) < 1):
        raise ConfigError("model.channels", model.channels, "must list at least one positive channel count")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device", str(device), "CUDA was asked for but torch sees no GPU; use device: cpu")
    with torch.random.fork_rng(devices=[]):
        pol = PolicyNet(tuple(obs_shape), model, action_dim).to(dev, dtype)
        val = ValueNet(tuple(obs_shape), model).to(dev, dtype)
    for p in list(pol.parameters()) + list(val.parameters()):
        p.requires_grad_(False)
    return Networks(obs_shape=tuple(obs_shape), model=model, action_dim=action_dim, device=dev, dtype=dtype,
                    seed=seed, policy=pol, value=val,
                    policy_keys=tuple(k for k, _ in pol.named_parameters()),
                    value_keys=tuple(k for k, _ in val.named_parameters()))


def _mlp_encoder(params: Params, x: Tensor, layers: int) -> Tensor:
    """:class:`MLPEncoder` with ``params`` (its ``encoder.net.*`` entries): the module's own ops."""
    for i in range(layers):
        x = torch.tanh(F.linear(x, params[f"encoder.net.{2 * i}.weight"], params[f"encoder.net.{2 * i}.bias"]))
    return x


def _features(nets: Networks, theta: Params, x: Tensor) -> Tensor:
    if len(nets.obs_shape) == 1:
        return _mlp_encoder(theta, x, len(nets.model.mlp_hidden))
    enc = {k[len("encoder."):]: v for k, v in theta.items() if k.startswith("encoder.")}
    return functional_call(nets.policy.encoder, enc, (x,))


def _policy_forward(nets: Networks, theta: Params, x: Tensor) -> tuple[Tensor, Tensor]:
    """:class:`PolicyNet` with ``theta``: ``(tanh-bounded mean, log_std)``.

    The MLP is computed here with the module's own ops (``F.linear``, ``tanh``: the same values bit
    for bit, a test pins it) instead of through ``functional_call``, whose parameter swap into the
    template module is Python work that holds the GIL while Meta-RL runs tasks on threads; the CNN
    goes through ``functional_call``.
    """
    if len(nets.obs_shape) != 1:
        return functional_call(nets.policy, theta, (x,))
    return torch.tanh(F.linear(_features(nets, theta, x), theta["mu.weight"], theta["mu.bias"])), theta["log_std"]


def _value_forward(nets: Networks, phi: Params, x: Tensor) -> Tensor:
    """:class:`ValueNet` with ``phi`` (``x``: features with a shared encoder); direct for the MLP, as above."""
    if nets.model.shared_encoder:
        h = torch.relu(F.linear(x, phi["fc.weight"], phi["fc.bias"]))
    elif len(nets.obs_shape) == 1:
        h = _mlp_encoder(phi, x, len(nets.model.mlp_hidden))
    else:
        return functional_call(nets.value, phi, (x,))
    return F.linear(h, phi["v.weight"], phi["v.bias"]).squeeze(-1)


def policy_mean_log_std(nets: Networks, theta: Params, obs: np.ndarray | Tensor) -> tuple[Tensor, Tensor]:
    """Mean ``(B, A)`` and clamped log standard deviation ``(B, A)`` of pi_theta(.|s)."""
    mu, log_std = _policy_forward(nets, theta, nets.to_input(obs))
    return mu, torch.clamp(log_std, min=nets.model.min_log_std).expand_as(mu)


def gaussian_kl(nets: Networks, theta_old: Params, theta_new: Params, obs: np.ndarray | Tensor) -> Tensor:
    """Mean over the rows of ``obs`` of KL(pi_old(.|s) || pi_new(.|s)), summed over action dims.

    For diagonal Gaussians: log(s_n / s_o) + (s_o^2 + (m_o - m_n)^2) / (2 s_n^2) - 1/2 per dim.
    The test-time trust region (:func:`adaptdrive.learn.rules.trust_region_step`) bounds it.
    """
    x = nets.to_input(obs)
    return gaussian_kl_of(*policy_mean_log_std(nets, theta_old, x), *policy_mean_log_std(nets, theta_new, x))


def gaussian_kl_of(mu_o: Tensor, ls_o: Tensor, mu_n: Tensor, ls_n: Tensor) -> Tensor:
    """:func:`gaussian_kl` from the two policies' means and log standard deviations ``(B, A)``."""
    var_o, var_n = torch.exp(2 * ls_o), torch.exp(2 * ls_n)
    kl = ls_n - ls_o + (var_o + (mu_o - mu_n) ** 2) / (2 * var_n) - 0.5
    return kl.sum(-1).mean()


def policy_dist(nets: Networks, theta: Params, obs: np.ndarray | Tensor) -> torch.distributions.Distribution:
    """pi_theta(.|s): an ``Independent(Normal)`` over the action vector (log_prob sums over dims).

    Args:
        nets: the networks.
        theta: policy parameters.
        obs: ``(B, C, H, W)`` uint8 array/tensor, or an already scaled float tensor.
    """
    mu, log_std = _policy_forward(nets, theta, nets.to_input(obs))
    std = torch.clamp(log_std, min=nets.model.min_log_std).exp().expand_as(mu)
    return torch.distributions.Independent(torch.distributions.Normal(mu, std, validate_args=False), 1,
                                           validate_args=False)


def values(nets: Networks, phi: Params, obs: np.ndarray | Tensor, theta: Params | None = None) -> Tensor:
    """V_phi(s) of a batch, shape ``(B,)``.

    Args:
        nets: the networks.
        phi: value parameters.
        obs: ``(B, C, H, W)`` observations (uint8 or scaled float).
        theta: the policy parameters; required with ``ModelConfig.shared_encoder`` (their encoder
            features are used, detached).

    Raises:
        ConfigError: shared encoder without ``theta``.
    """
    x = nets.to_input(obs)
    if nets.model.shared_encoder:
        if theta is None:
            raise ConfigError("model.shared_encoder", True, "values() needs theta (the shared encoder's owner)")
        x = _features(nets, theta, x).detach()
    return _value_forward(nets, phi, x)


def _shifted_linear(x: Tensor, weight: Tensor, bias: Tensor, d_weight: Tensor, d_bias: Tensor) -> Tensor:
    """``F.linear`` of ``x[i]`` ``(m, B, in)`` with ``weight + d_weight[i]``, ``bias + d_bias[i]``: ``(m, B, out)``.

    Computed as x W^T + b on all m x B rows at once plus the constant shifts' own products, so the
    gradient reaches ``weight`` as one matrix product over every row rather than as m per-task
    weight gradients summed (the shifts take no gradient of their own).
    """
    m, rows = x.shape[0], x.shape[1]
    shared = F.linear(x.reshape(m * rows, -1), weight, bias).reshape(m, rows, -1)
    return shared + torch.baddbmm(d_bias.unsqueeze(1), x, d_weight.transpose(1, 2))


def _shifted_mlp(params: Params, deltas: Params, x: Tensor, layers: int) -> Tensor:
    """:func:`_mlp_encoder` with ``params + deltas[i]`` on ``x[i]`` (:func:`_shifted_linear`)."""
    for i in range(layers):
        w, b = f"encoder.net.{2 * i}.weight", f"encoder.net.{2 * i}.bias"
        x = torch.tanh(_shifted_linear(x, params[w], params[b], deltas[w], deltas[b]))
    return x


def shifted_log_prob(nets: Networks, theta: Params, deltas: Params, obs: Tensor, actions: Tensor) -> Tensor:
    """The log-probs log pi_{theta + Delta_i}(a|s) of m constant shifts of one theta: ``(m, B)``.

    ``deltas`` entries are ``(m, ...)`` (no gradient of their own), ``obs`` ``(m, B, ...)`` already
    the networks' input (:meth:`Networks.to_input`), ``actions`` ``(m, B, A)``. The values are those
    of :func:`policy_dist` with theta + deltas[i] on ``obs[i]``; with the MLP the gradient reaches
    theta through one pass (:func:`_shifted_linear`), the CNN runs m parameter sets under
    :func:`torch.func.vmap`. Meta-RL's batched outer step (``MetaLearner._batched_outer_backward``).
    """
    if len(nets.obs_shape) == 1:
        h = _shifted_mlp(theta, deltas, obs, len(nets.model.mlp_hidden))
        mu = torch.tanh(_shifted_linear(h, theta["mu.weight"], theta["mu.bias"], deltas["mu.weight"],
                                        deltas["mu.bias"]))
        log_std = theta["log_std"] + deltas["log_std"]
    else:
        thetas = {k: v.unsqueeze(0) + deltas[k] for k, v in theta.items()}
        mu, log_std = torch.func.vmap(lambda th, x: _policy_forward(nets, th, x))(thetas, obs)
    if log_std.dim() == mu.dim() - 1:  # one state-independent log_std per task: (m, A) -> (m, 1, A)
        log_std = log_std.unsqueeze(1)
    std = torch.clamp(log_std, min=nets.model.min_log_std).exp().expand_as(mu)
    return torch.distributions.Normal(mu, std, validate_args=False).log_prob(actions).sum(-1)


def shifted_values(nets: Networks, phi: Params, deltas: Params, obs: Tensor, theta: Params | None = None,
                   theta_deltas: Params | None = None) -> Tensor:
    """V_{phi + Delta_i}(s) of m constant shifts of one phi on ``obs[i]``: ``(m, B)`` (see :func:`shifted_log_prob`).

    With ``ModelConfig.shared_encoder`` the critic reads the detached features of theta +
    ``theta_deltas[i]``, as :func:`values` reads theta's.
    """
    if nets.model.shared_encoder and (theta is None or theta_deltas is None):
        raise ConfigError("model.shared_encoder", True, "shifted_values() needs theta and its shifts")
    if len(nets.obs_shape) != 1:
        phis = {k: v.unsqueeze(0) + deltas[k] for k, v in phi.items()}
        if nets.model.shared_encoder:
            thetas = {k: v.unsqueeze(0) + theta_deltas[k] for k, v in theta.items()}
            return torch.func.vmap(lambda ph, th, x: _value_forward(nets, ph, _features(nets, th, x).detach()))(
                phis, thetas, obs)
        return torch.func.vmap(lambda ph, x: _value_forward(nets, ph, x))(phis, obs)
    if nets.model.shared_encoder:
        h = torch.relu(_shifted_linear(_shifted_mlp(theta, theta_deltas, obs, len(nets.model.mlp_hidden)).detach(),
                                       phi["fc.weight"], phi["fc.bias"], deltas["fc.weight"], deltas["fc.bias"]))
    else:
        h = _shifted_mlp(phi, deltas, obs, len(nets.model.mlp_hidden))
    return _shifted_linear(h, phi["v.weight"], phi["v.bias"], deltas["v.weight"], deltas["v.bias"]).squeeze(-1)


_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def logp_of_noise(eps: Any, log_std: Any) -> Any:
    """Log-density of mu + std * eps under N(mu, std), summed over action dims (torch or numpy alike).

    It depends on the noise ``eps`` and the log standard deviation only, not on the mean.
    """
    return (-0.5 * eps * eps - log_std - _HALF_LOG_2PI).sum(-1)


def inference_policy(nets: Networks, theta: Params) -> nn.Module:
    """A detached copy of the policy module holding ``theta``, for acting only.

    The one place a module is copied: once per collection (not per step), because a plain module
    call skips the parameter swap of ``functional_call`` and, on CPU, runs its convolutions in
    ``channels_last`` layout. Together that took ``act`` for the 64 px CNN from 0.99 to 0.69 ms
    per env step (2 workers, lockstep, quiet 2-core machine; benchmarks/throughput.py); the
    outputs equal :func:`policy_mean_log_std` to float rounding.
    """
    module = copy.deepcopy(nets.policy)
    module.load_state_dict({k: v.detach() for k, v in theta.items()}, strict=True)
    module.requires_grad_(False)
    if nets.device.type == "cpu" and len(nets.obs_shape) == 3:
        module = module.to(memory_format=torch.channels_last)
    return module


def _inference_input(nets: Networks, obs: np.ndarray) -> Tensor:
    x = nets.to_input(obs)
    return x.contiguous(memory_format=torch.channels_last) if nets.device.type == "cpu" and x.dim() == 4 else x


def make_act_fn(nets: Networks, thetas: Sequence[Params], *, deterministic: bool = False,
                generator: torch.Generator | None = None) -> ActFn:
    """An :data:`~adaptdrive.sampling.base.ActFn` sampling from pi_{thetas[task_id]}.

    Rows are grouped by task id and each distinct theta (by identity: tasks given the same dict
    share it) runs one batched forward pass.

    Args:
        nets: the networks.
        thetas: one parameter dict per task of the collection (indexed by ``task_ids``).
        deterministic: return the mean action instead of a sample.
        generator: torch generator for the action noise (reproducible collections).

    Returns:
        ``act(obs, task_ids) -> (actions, extras)``: raw (unclipped) actions ``(B, A)`` float32
        and extras ``logp`` (B,) and ``mean`` (B, A).
    """
    # tasks sharing one parameter dict (e.g. every pre-update rollout of a meta-batch) share a forward
    group_of: list[int] = []
    frozen: list[nn.Module] = []
    seen: dict[int, int] = {}
    for th in thetas:
        if id(th) not in seen:
            seen[id(th)] = len(frozen)
            frozen.append(inference_policy(nets, th))
        group_of.append(seen[id(th)])
    group_arr = np.asarray(group_of, dtype=np.int64)
    worker = WorkerPolicy(nets, [frozen[g].state_dict() for g in range(len(frozen))], group_of, deterministic)

    def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        ids = group_arr[np.asarray(task_ids, dtype=np.int64)]
        b = len(ids)
        actions = np.zeros((b, nets.action_dim), np.float32)
        means = np.zeros((b, nets.action_dim), np.float32)
        logp = np.zeros((b,), np.float32)
        with torch.inference_mode():
            for tid in np.unique(ids):
                rows = np.nonzero(ids == tid)[0]
                mu, log_std = frozen[int(tid)](_inference_input(nets, obs[rows]))
                log_std = torch.clamp(log_std, min=nets.model.min_log_std).expand_as(mu)
                if deterministic:
                    eps = torch.zeros_like(mu)
                else:
                    eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
                a = mu + log_std.exp() * eps
                actions[rows] = a.cpu().numpy()
                means[rows] = mu.cpu().numpy()
                # log N(a; mu, std) summed over action dims, with (a - mu) / std = eps exactly
                logp[rows] = logp_of_noise(eps, log_std).cpu().numpy()
        return actions, {"logp": logp, "mean": means}

    act.worker_policy = worker  # type: ignore[attr-defined]  # what a sampler's workers need to act themselves
    return act


class WorkerPolicy:
    """pi_theta for a worker process that acts itself (``sampler.inference: worker``); picklable.

    Holds what :func:`make_act_fn` acts with -- the architecture and one parameter set per distinct
    theta, as numpy arrays -- and builds, in the worker, a one-row actor with the same outputs
    (action, ``logp``, ``mean``) as ``make_act_fn``'s batched one. The action noise comes from the
    worker's generator (seeded per (task, env) pair by the sampler), not from the learner's.
    """

    def __init__(self, nets: Networks, states: Sequence[dict[str, Tensor]], group_of: Sequence[int],
                 deterministic: bool) -> None:
        self.obs_shape, self.model, self.action_dim = nets.obs_shape, nets.model, nets.action_dim
        # numpy, not tensors: a tensor goes through a pipe as a shared-memory file descriptor (a dup, an
        # mmap and a storage on each side), which cost the 20-step test-time collections more than the
        # 20 simulator steps; arrays pickle as plain bytes
        self.states = [{k: v.detach().to("cpu").numpy().copy() for k, v in st.items()} for st in states]
        self.group_of = [int(g) for g in group_of]
        self.deterministic = bool(deterministic)

    def group(self, task_index: int) -> int:
        """Which parameter set acts for the collection's task ``task_index``."""
        return self.group_of[task_index]

    def actor(self, group: int) -> "OneRowActor":
        """The actor of one parameter set (on CPU; the worker runs it on one torch thread)."""
        state = self.states[group]
        if len(self.obs_shape) == 1:  # the MLP: numpy layers straight from the arrays, no module built
            return OneRowActor(None, self.model.min_log_std, self.deterministic, state=state)
        module = PolicyNet(self.obs_shape, self.model, self.action_dim)
        module.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()}, strict=True)
        module.requires_grad_(False)
        return OneRowActor(module, self.model.min_log_std, self.deterministic)


class OneRowActor:
    """Acts on one observation at a time in a worker, the noise of a whole chunk drawn at once.

    The log standard deviation is a state-independent parameter, so the standard deviation, the
    noise ``eps`` of the chunk and the log-densities ``log N(mu + std * eps; mu, std)`` need no
    forward pass; per step only the mean is computed. An MLP policy (given as its ``state``, the
    arrays of a :class:`PolicyNet` state dict) runs as numpy matrix-vector products: one row through
    torch's module calls cost about as much again as the products themselves
    (benchmarks/throughput.py, worker mode). A CNN policy runs its ``module``.
    """

    def __init__(self, module: nn.Module | None, min_log_std: float, deterministic: bool,
                 state: dict[str, np.ndarray] | None = None) -> None:
        self.module, self.deterministic = module, deterministic
        self.layers: list[tuple[np.ndarray, np.ndarray]] | None = None
        if state is not None:
            log_std = np.asarray(state["log_std"], np.float32)
            hidden = sorted({int(k.split(".")[2]) for k in state if k.startswith("encoder.net.")})
            names = [f"encoder.net.{i}" for i in hidden] + ["mu"]
            self.layers = [(np.ascontiguousarray(state[f"{n}.weight"].T), state[f"{n}.bias"].copy()) for n in names]
        else:
            assert module is not None  # internal invariant: a module or a state
            log_std = module.log_std.detach().numpy()
        self.log_std = np.maximum(log_std, np.float32(min_log_std)).astype(np.float32)
        self.std = np.exp(self.log_std)

    def noise(self, n: int, generator: torch.Generator | None) -> tuple[np.ndarray, np.ndarray]:
        """``eps`` (n, A) for the next n steps (zeros for the mean action) and their log-densities (n,)."""
        shape = (n, self.log_std.shape[0])
        eps = np.zeros(shape, np.float32) if self.deterministic else \
            torch.randn(shape, generator=generator).numpy()
        return eps, logp_of_noise(eps, self.log_std).astype(np.float32)

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The mean action (A,) at one observation."""
        if self.layers is not None:
            h = np.asarray(obs, np.float32)
            for w, b in self.layers:  # tanh after every layer: the encoder's and the bounded mean's
                h = np.tanh(h @ w + b)
            return h
        with torch.inference_mode():
            return self.module(float_input(obs[None]))[0][0].numpy()
