"""The k-step state predictor: a plain ``nn.Module`` (LSTM or GRU encoder, direct multi-horizon head).

Input per history step: the normalized state, the six slot presence bits and the one-hot executed
action (the current action included). The encoder's last hidden state feeds one linear head that
outputs all k future states at once as normalized deltas. The deltas are residuals on the
constant-relative-velocity extrapolation of the last state (occupied slots move by ``j * dt * dv``),
so a head that outputs zero *is* that physics baseline and training only learns the corrections:
reactions of traffic and of the behaviour policy, lane changes, slots changing vehicle.
``forward`` returns physical states. Normalization tensors and the step times are buffers, so they
travel with the weights.
"""

from __future__ import annotations

import torch
from torch import nn

from safelane.core.definitions import N_ACTIONS, STATE_DIM
from safelane.predictor.config import PredictorConfig

from .features import DV_COLUMNS, DX_COLUMNS, INPUT_DIM, N_SLOTS
from .normalizer import Normalizer

OUTPUT_DEAD_ZONE = 0.05
"""Head outputs within this many output units of zero are exactly zero (``softshrink``).

Constant velocity is exact for ~95 % of slot entries at step 1 (the simulator integrates
``dx`` with the speeds at the start of the step); without a dead zone the network's output noise on
those entries costs more than it gains on the rest."""


class StatePredictor(nn.Module):
    """Predict ``s_{t+1..t+k}`` from ``(s_{t-h+1..t}, a_{t-h+1..t})``.

    Args:
        config: the architecture.
        normalizer: training-split statistics (mean/std of states and of deltas).
        sensing_range_m: distance beyond which a slot is empty (for the presence bits).
        dt_s: the environment's step, for the constant-velocity extrapolation.
    """

    def __init__(self, config: PredictorConfig, normalizer: Normalizer,
                 sensing_range_m: float = 120.0, dt_s: float = 1.0) -> None:
        super().__init__()
        self.config = config
        rnn = nn.GRU if config.cell == "gru" else nn.LSTM
        self.encoder = rnn(INPUT_DIM, config.hidden, config.layers, batch_first=True)
        self.head = nn.Linear(config.hidden, config.modes * config.horizon * STATE_DIM)
        multi = config.modes > 1
        self.mode_head = nn.Linear(config.hidden, config.modes) if multi else None
        self.scale_head = nn.Linear(config.hidden, config.modes * config.horizon) if multi else None
        self.risk_head = nn.Linear(config.hidden, config.horizon + 1) if config.risk_head else None
        self.action_risk_head = nn.Linear(config.hidden, N_ACTIONS) if config.per_action_risk else None
        self.register_buffer("state_mean", torch.as_tensor(normalizer.state_mean))
        self.register_buffer("state_std", torch.as_tensor(normalizer.state_std))
        self.register_buffer("delta_std", torch.as_tensor(normalizer.delta_std))
        self.register_buffer("dx_index", torch.tensor(DX_COLUMNS))
        self.register_buffer("dv_index", torch.tensor(DV_COLUMNS))
        steps = torch.arange(1, config.horizon + 1, dtype=torch.float32)[:, None]
        self.register_buffer("step_s", steps * dt_s)
        self.sensing_range_m, self.dt_s = float(sensing_range_m), float(dt_s)

    def features(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``(n, h, INPUT_DIM)`` encoder inputs."""
        norm = (states - self.state_mean) / self.state_std
        present = (states.index_select(-1, self.dx_index).abs() < self.sensing_range_m).to(states.dtype)
        onehot = nn.functional.one_hot(actions.clamp(0, N_ACTIONS - 1).long(), N_ACTIONS).to(states.dtype)
        return torch.cat([norm, present, onehot], dim=-1)

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predicted physical states ``(n, k, 20)`` for ``states (n, h, 20)`` and ``actions (n, h)``."""
        return self.denormalize(states, self.normalized_deltas(states, actions))

    def encode(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The encoder's last hidden state ``(n, hidden)``."""
        out, _ = self.encoder(self.features(states, actions))
        return out[:, -1]

    def deltas_from(self, code: torch.Tensor) -> torch.Tensor:
        """Normalized residuals ``(n, k, 20)`` from an encoding (the quantity the state loss compares).

        With several modes, those of the most probable trajectory.
        """
        deltas = self.mode_deltas(code)
        if self.mode_head is None:
            return deltas[:, 0]
        top = self.mode_head(code).argmax(dim=-1)  # a gather, not fancy indexing: exports with a free batch
        return deltas.gather(1, top[:, None, None, None].expand(-1, 1, *deltas.shape[2:]))[:, 0]

    def mode_deltas(self, code: torch.Tensor) -> torch.Tensor:
        """Normalized residuals ``(n, K, k, 20)`` of every trajectory."""
        raw = self.head(code).view(-1, self.config.modes, self.config.horizon, STATE_DIM)
        return nn.functional.softshrink(raw, OUTPUT_DEAD_ZONE)

    def mode_logits(self, code: torch.Tensor) -> torch.Tensor:
        """``(n, K)`` logits of the trajectories' probabilities (K > 1)."""
        if self.mode_head is None:
            raise ValueError("this predictor has one mode")
        return self.mode_head(code)

    def mode_log_scales(self, code: torch.Tensor) -> torch.Tensor:
        """``(n, K, k)`` log Laplace scales of each trajectory's gap features, in normalized units (K > 1)."""
        if self.scale_head is None:
            raise ValueError("this predictor has one mode")
        return self.scale_head(code).view(-1, self.config.modes, self.config.horizon).clamp(-7.0, 7.0)

    def modes(self, states: torch.Tensor, actions: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every trajectory ``(n, K, k, 20)`` in physical units (K > 1).

        Returns them with their probabilities ``(n, K)`` and the Laplace scales ``(n, K, k, 6)`` of their
        gap features in metres.
        """
        code = self.encode(states, actions)
        trajectories = self.extrapolate(states)[:, None] + self.mode_deltas(code) * self.delta_std
        scales = self.mode_log_scales(code).exp()[..., None] * self.delta_std[:, self.dx_index]
        return trajectories, torch.softmax(self.mode_logits(code), dim=-1), scales

    def normalized_deltas(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The head's output ``(n, k, 20)`` for windows."""
        return self.deltas_from(self.encode(states, actions))

    def risk_logits(self, code: torch.Tensor) -> torch.Tensor:
        """Logits ``(n, k + 1)`` of ``P(violation at step 1..k)`` then ``P(violation within k)``."""
        if self.risk_head is None:
            raise ValueError("this predictor has no risk head")
        return self.risk_head(code)

    def risk_probabilities(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``(n, k + 1)``: ``P(violation at step 1..k)`` then ``P(violation within k)`` for windows."""
        return torch.sigmoid(self.risk_logits(self.encode(states, actions)))

    def encode_before_action(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The encoding ``(n, hidden)`` of the history up to the current state, the current action left out.

        The last step's one-hot is zeroed, so the encoding does not depend on ``actions[:, -1]``: the
        per-action head scores every candidate from it at once.
        """
        x = self.features(states, actions).clone()
        x[:, -1, -N_ACTIONS:] = 0
        out, _ = self.encoder(x)
        return out[:, -1]

    def action_risk_logits(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Logits ``(n, 8)`` of each candidate action's ``P(violation or collision within k)``."""
        if self.action_risk_head is None:
            raise ValueError("this predictor has no per-action risk head")
        return self.action_risk_head(self.encode_before_action(states, actions))

    def extrapolate(self, states: torch.Tensor) -> torch.Tensor:
        """``(n, k, 20)`` constant-relative-velocity extrapolation of the last state (the residual base)."""
        last = states[:, -1:, :]
        dx = last.index_select(-1, self.dx_index)
        present = (dx.abs() < self.sensing_range_m).to(states.dtype)
        moved = dx + self.step_s * last.index_select(-1, self.dv_index) * present     # (n, k, 6)
        base = last.expand(-1, self.config.horizon, -1).clone()
        base[..., self.dx_index] = moved
        return base

    def denormalize(self, states: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
        """Physical states from normalized residuals on the extrapolation."""
        return self.extrapolate(states) + deltas * self.delta_std


assert N_SLOTS == len(DX_COLUMNS)
