"""A policy's networks rebuilt from its saved weights as plain torch, without Stable-Baselines3.

The weights are the SB3 policy's ``state_dict()`` (target networks left out). Each algorithm
keeps its deterministic actor and its first critic under its own names; :func:`build_networks`
reads those layouts, checks every size against the manifest and returns the forward passes as
bare tensor functions, which compute exactly what SB3's modules compute (same kernels, same
float32 arithmetic), so a decoded plan never differs from SB3's ``predict``.

For the service, two numpy forward passes over the same weights, equal to the modules' to
float32 rounding, not bit for bit (the sums run in another order): the actor
(:class:`NumpyActor`; on this machine OpenBLAS's matrix-vector product takes a third of the time
of torch's MKL one for the 256 x 1,681 output layer), and Q of whole plans (:class:`PlanCritic`),
with the critic's first layer folded around the plans' encoding: that encoding is -1 everywhere
but one +1 per acting cutter, so the first layer is a constant plus a few of its columns. Its
layers are compiled loops (:func:`_plan_first_layer`, :func:`_dense_rows`): for three plans
they take half the time of numpy's calls, whose per-call cost and OpenBLAS's small
matrix-matrix product dominate at that size.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numba
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

__all__ = [
    "NumpyActor",
    "PlanCritic",
    "PolicyNetworks",
    "TARGET_PREFIXES",
    "build_networks",
    "warm_up_network_kernels",
]

# SB3's target networks: not saved (not needed to act, and they would double the file).
TARGET_PREFIXES = ("actor_target.", "critic_target.")
Algorithm = Literal["TD3", "DDPG", "SAC", "PPO", "A2C"]


def _activation(name: str) -> nn.Module:
    return nn.Tanh() if name == "tanh" else nn.ReLU()


def _linear_layers(weights: dict[str, torch.Tensor], prefix: str) -> list[nn.Linear]:
    """The Linear layers stored under ``prefix`` (``prefix.N.weight`` or ``prefix.weight``)."""
    if f"{prefix}.weight" in weights:
        indices: list[str | None] = [None]
    else:
        pattern = re.compile(rf"^{re.escape(prefix)}\.(\d+)\.weight$")
        found = sorted(int(m.group(1)) for k in weights if (m := pattern.match(k)))
        indices = [str(i) for i in found]
    layers = []
    for index in indices:
        stem = prefix if index is None else f"{prefix}.{index}"
        weight, bias = weights.get(f"{stem}.weight"), weights.get(f"{stem}.bias")
        if weight is None or bias is None or weight.ndim != 2 or bias.shape != weight.shape[:1]:
            raise KeyError(f"{stem}: missing or malformed Linear weight/bias")
        layer = nn.Linear(weight.shape[1], weight.shape[0])
        with torch.no_grad():
            layer.weight.copy_(weight)
            layer.bias.copy_(bias)
        layers.append(layer)
    if not layers:
        raise KeyError(f"{prefix}: no layers in the weights")
    return layers


def _mlp(layers: list[nn.Linear], activation: str, *, after_last: bool) -> nn.Sequential:
    modules: list[nn.Module] = []
    for i, layer in enumerate(layers):
        modules.append(layer)
        if i < len(layers) - 1 or after_last:
            modules.append(_activation(activation))
    return nn.Sequential(*modules)


def _forward_steps(module: nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    """The same computation as calling ``module`` (a Sequential of Linear, ReLU and Tanh), as
    the bare tensor functions: ``nn.Module.__call__`` checks for hooks on every layer, which
    costs as much as the small layers themselves. The kernels are the modules' own, so the
    outputs are bit-identical."""
    steps: list[Callable[[torch.Tensor], torch.Tensor]] = []

    def flatten(part: nn.Module) -> None:
        if isinstance(part, nn.Sequential):
            for child in part:
                flatten(child)
        elif isinstance(part, nn.Linear):
            steps.append(functools.partial(F.linear, weight=part.weight, bias=part.bias))
        elif isinstance(part, nn.ReLU):
            steps.append(torch.relu)
        elif isinstance(part, nn.Tanh):
            steps.append(torch.tanh)
        else:
            steps.append(part)

    flatten(module)

    def forward(x: torch.Tensor) -> torch.Tensor:
        for step in steps:
            x = step(x)
        return x

    return forward


_NO_ACTIVATION = 0
_ACTIVATIONS = {"relu": 1, "tanh": 2}


@numba.njit(cache=True, nogil=True, inline="always")
def _activate(value, activation):  # pragma: no cover - compiled
    if activation == 1:
        # NaN passes, as through torch's ReLU.
        return value if (value > 0 or value != value) else np.float32(0.0)
    if activation == 2:
        return np.tanh(value)
    return value


@numba.njit(cache=True, nogil=True, inline="always")
def _affine(x, weight_t, bias, acc):  # pragma: no cover - compiled
    """``acc = x @ weight_t + bias`` in float64 (torch's float32 sums round at every step, so
    rounded once this is the module's value to its own rounding). A row of ``weight_t`` whose
    input is 0 is never read: after a ReLU half the inputs are, and the weights are most of the
    memory a request touches."""
    n_out = weight_t.shape[1]
    for k in range(n_out):
        acc[k] = bias[k]
    for i in range(x.shape[0]):
        xi = np.float64(x[i])
        if xi != 0.0:
            for k in range(n_out):
                acc[k] += xi * weight_t[i, k]


@numba.njit(cache=True, nogil=True, inline="always")
def _dense_row(x, weight_t, bias, activation, out):  # pragma: no cover - compiled
    """``out = activation(x @ weight_t + bias)`` for one row, float32 in and out, summed as
    :func:`_affine` sums."""
    acc = np.empty(weight_t.shape[1], dtype=np.float64)
    _affine(x, weight_t, bias, acc)
    for k in range(acc.shape[0]):
        out[k] = _activate(np.float32(acc[k]), activation)


@numba.njit(cache=True, nogil=True)
def _dense_rows(x, weight_t, bias, activation, out):  # pragma: no cover - compiled
    """:func:`_dense_row` for each row of ``x`` into the same row of ``out``."""
    for r in range(x.shape[0]):
        _dense_row(x[r], weight_t, bias, activation, out[r])


@numba.njit(cache=True, nogil=True)
def _plan_first_layer(
    obs, obs_weight_t, bias, act_columns, indices, offsets, activation, out
):  # pragma: no cover - compiled
    """The critic's first layer for each plan (:class:`PlanCritic`): the observation's part
    once, then per plan ``offsets[r]:offsets[r + 1]`` of ``indices``, the columns of its acting
    cutters; summed in float64 as :func:`_affine`."""
    n_out = obs_weight_t.shape[1]
    base = np.empty(n_out, dtype=np.float64)
    _affine(obs, obs_weight_t, bias, base)
    acc = np.empty(n_out, dtype=np.float64)
    for r in range(offsets.shape[0] - 1):
        for k in range(n_out):
            acc[k] = base[k]
        for j in range(offsets[r], offsets[r + 1]):
            column = indices[j]
            for k in range(n_out):
                acc[k] += act_columns[column, k]
        for k in range(n_out):
            out[r, k] = _activate(np.float32(acc[k]), activation)


def warm_up_network_kernels() -> None:
    """Compile (or load from numba's cache) the layers' kernels now, not on the first request."""
    weight = np.ones((2, 2), dtype=np.float32)
    hidden = np.empty((1, 2), dtype=np.float32)
    _dense_rows(np.ones((1, 2), dtype=np.float32), weight, np.zeros(2, dtype=np.float32), 1, hidden)
    _plan_first_layer(
        np.ones(2, dtype=np.float32), weight, np.zeros(2), weight, np.zeros(1, dtype=np.intp),
        np.array([0, 1], dtype=np.intp), 1, hidden,
    )


class NumpyActor:
    """The actor's forward pass (a Sequential of Linear, ReLU and Tanh) in numpy, float32 as the
    module: its output to float32 rounding. The weights are copied, transposed, when the
    checkpoint loads (a loaded checkpoint's weights never change). OpenBLAS's matrix-vector
    product, not a compiled loop like :func:`_dense_row`: the 256 x 1,681 output layer is
    memory-bound and BLAS reads it faster."""

    def __init__(self, module: nn.Module) -> None:
        self.steps: list[tuple[np.ndarray, np.ndarray] | str] = []

        def flatten(part: nn.Module) -> None:
            if isinstance(part, nn.Sequential):
                for child in part:
                    flatten(child)
            elif isinstance(part, nn.Linear):
                self.steps.append(
                    (
                        np.ascontiguousarray(part.weight.detach().numpy().T),
                        part.bias.detach().numpy().copy(),
                    )
                )
            elif isinstance(part, nn.ReLU):
                self.steps.append("relu")
            elif isinstance(part, nn.Tanh):
                self.steps.append("tanh")
            else:
                raise ValueError(f"no numpy forward for {type(part).__name__}")

        flatten(module)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        hidden = np.asarray(observation, dtype=np.float32).reshape(-1)
        for step in self.steps:
            if step == "relu":
                np.maximum(hidden, 0.0, out=hidden)
            elif step == "tanh":
                np.tanh(hidden, out=hidden)
            else:
                weight_t, bias = step
                hidden = hidden @ weight_t
                hidden += bias
        return hidden


class PlanCritic:
    """Q(s, plan) of a critic that takes the action, for plans in the canonical encoding
    (:func:`tbmsim.actions.encode_targets`: +1 at ``cutter * n + target`` of each acting
    cutter, -1 elsewhere), as numpy.

    The service asks it for three plans on every request; torch's full first layer multiplies
    the whole ``n*n`` encoding (1,681 values for 41 cutters) for each of them. Here the first
    layer is ``W_obs @ obs + (b - W_act.sum(1)) + 2 * sum of W_act's columns of the acting
    cutters``, the same function of the same float32 weights. The weights are copied and folded
    when the checkpoint loads: a loaded checkpoint is for inference, its weights never change.
    """

    def __init__(self, layers: list[nn.Linear], activation: str, observation_size: int,
                 n_cutters: int) -> None:
        first = layers[0].weight.detach().numpy().astype(np.float64)
        self.n_cutters = n_cutters
        self.observation_size = observation_size
        self._obs_weight_t = np.ascontiguousarray(first[:, :observation_size].T, dtype=np.float32)
        acts = first[:, observation_size:]
        # The encoding of "nothing acts" (-1 everywhere), summed in float64 once: 1,681 terms;
        # kept in float64, the first layer's sums are (_plan_first_layer).
        self._bias = layers[0].bias.detach().numpy() - acts.sum(axis=1)
        # Row k: twice the column of encoding index k, what turning its -1 into +1 adds.
        self._act_columns = np.ascontiguousarray(2.0 * acts.T, dtype=np.float32)
        self._rest = [
            (
                np.ascontiguousarray(layer.weight.detach().numpy().T),
                np.ascontiguousarray(layer.bias.detach().numpy()),
            )
            for layer in layers[1:]
        ]
        self._tanh = activation == "tanh"

    def values(self, observation: np.ndarray, acting: Sequence[Sequence[int]]) -> np.ndarray:
        """Q for each plan, a plan given as its encoding indices (``cutter * n + target`` of
        each acting cutter, each cutter at most once): float32, one per plan. Compiled passes
        (:func:`_plan_first_layer`, then :func:`_dense_rows` per layer)."""
        obs = np.asarray(observation, dtype=np.float32).reshape(-1)
        if obs.shape[0] != self.observation_size:
            raise ValueError(
                f"observation: expected {self.observation_size} values, got {obs.shape[0]}"
            )
        # A few plans of a few indices each: Python lists are cheaper to build than numpy's.
        flat: list[int] = []
        offsets = [0]
        for indices in acting:
            flat.extend(indices)
            offsets.append(len(flat))
        size = self._act_columns.shape[0]
        if flat and (min(flat) < 0 or max(flat) >= size):
            raise ValueError(f"acting: an encoding index is outside 0..{size - 1}")
        hidden = np.empty((len(acting), self._bias.shape[0]), dtype=np.float32)
        activation = _ACTIVATIONS["tanh" if self._tanh else "relu"]
        _plan_first_layer(
            np.ascontiguousarray(obs), self._obs_weight_t, self._bias, self._act_columns,
            np.array(flat, dtype=np.intp), np.array(offsets, dtype=np.intp), activation, hidden,
        )
        last = len(self._rest) - 1
        for k, (weight_t, bias) in enumerate(self._rest):
            out = np.empty((hidden.shape[0], weight_t.shape[1]), dtype=np.float32)
            _dense_rows(hidden, weight_t, bias, activation if k < last else 0, out)
            hidden = out
        return hidden.reshape(-1)


def _hidden_sizes(layers: list[nn.Linear]) -> list[int]:
    return [layer.out_features for layer in layers]


@dataclass
class PolicyNetworks:
    """The deterministic actor and the first critic (Q(s, a), or V(s) for PPO and A2C)."""

    actor: nn.Module
    critic: nn.Module
    critic_takes_action: bool
    clip_actions: bool
    plan_critic: PlanCritic | None = None
    """Q of plans in numpy (:class:`PlanCritic`), for a critic that takes the action."""
    numpy_actor: NumpyActor | None = None
    """The actor in numpy (:class:`NumpyActor`)."""
    actor_forward: Callable[[torch.Tensor], torch.Tensor] = field(init=False)
    critic_forward: Callable[[torch.Tensor], torch.Tensor] = field(init=False)

    def __post_init__(self) -> None:
        self.actor_forward = _forward_steps(self.actor)
        self.critic_forward = _forward_steps(self.critic)


def build_networks(
    algorithm: Algorithm,
    activation: str,
    net_arch: list[int],
    critic_arch: list[int],
    observation_size: int,
    action_size: int,
    weights: dict[str, torch.Tensor],
) -> PolicyNetworks:
    """Plain torch modules equal to the SB3 policy's deterministic actor and first critic; a
    KeyError or ValueError naming the layer when the weights do not fit the sizes given."""
    act = activation
    obs_dim, act_dim = observation_size, action_size
    if algorithm in ("TD3", "DDPG"):
        actor_layers = _linear_layers(weights, "actor.mu")
        actor_hidden = _hidden_sizes(actor_layers)[:-1]
        actor = nn.Sequential(_mlp(actor_layers, act, after_last=False), nn.Tanh())
    elif algorithm == "SAC":
        latent = _linear_layers(weights, "actor.latent_pi")
        mu = _linear_layers(weights, "actor.mu")
        actor_hidden = _hidden_sizes(latent)
        actor_layers = [*latent, *mu]
        # Deterministic SAC action: the squashed mean, tanh(mu(latent_pi(s))).
        actor = nn.Sequential(_mlp(latent, act, after_last=True), mu[0], nn.Tanh())
    else:
        latent = _linear_layers(weights, "mlp_extractor.policy_net")
        head = _linear_layers(weights, "action_net")
        actor_hidden = _hidden_sizes(latent)
        actor_layers = [*latent, *head]
        actor = nn.Sequential(_mlp(latent, act, after_last=True), head[0])
    if actor_hidden != list(net_arch):
        raise ValueError(f"actor hidden sizes {actor_hidden} differ from net_arch {net_arch}")
    if actor_layers[0].in_features != obs_dim:
        raise ValueError(
            f"actor input size {actor_layers[0].in_features} differs from observation_shape "
            f"[{obs_dim}]"
        )
    if actor_layers[-1].out_features != act_dim:
        raise ValueError(
            f"actor output size {actor_layers[-1].out_features} differs from action_shape "
            f"[{act_dim}]"
        )
    if algorithm in ("PPO", "A2C"):
        value_latent = _linear_layers(weights, "mlp_extractor.value_net")
        value_head = _linear_layers(weights, "value_net")
        critic_layers = [*value_latent, *value_head]
        critic = nn.Sequential(_mlp(value_latent, act, after_last=True), value_head[0])
        critic_in, takes_action = obs_dim, False
        critic_hidden = _hidden_sizes(value_latent)
    else:
        critic_layers = _linear_layers(weights, "critic.qf0")
        critic = _mlp(critic_layers, act, after_last=False)
        critic_in, takes_action = obs_dim + act_dim, True
        critic_hidden = _hidden_sizes(critic_layers)[:-1]
    if critic_hidden != list(critic_arch):
        raise ValueError(
            f"critic hidden sizes {critic_hidden} differ from critic_arch {list(critic_arch)}"
        )
    if critic_layers[0].in_features != critic_in or critic_layers[-1].out_features != 1:
        raise ValueError(
            f"critic maps {critic_layers[0].in_features} -> {critic_layers[-1].out_features}, "
            f"expected {critic_in} -> 1"
        )
    actor.eval()
    critic.eval()
    plan_critic = None
    n_cutters = int(round(act_dim**0.5))
    if takes_action and n_cutters * n_cutters == act_dim:
        plan_critic = PlanCritic(critic_layers, act, obs_dim, n_cutters)
    return PolicyNetworks(
        actor, critic, takes_action, clip_actions=algorithm in ("PPO", "A2C"),
        plan_critic=plan_critic, numpy_actor=NumpyActor(actor),
    )
