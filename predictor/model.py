"""The k-step state predictor: a plain ``nn.Module`` (LSTM or GRU encoder, direct multi-horizon head).

Input per history step: the normalized state, the six slot presence bits and the one-hot executed
action (the current action included). The encoder's last hidden state feeds one linear head that
outputs all k future states at once as normalized deltas from the last history state; ``forward``
returns physical states. Normalization tensors are buffers, so they travel with the weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from safelane.rl.definitions import N_ACTIONS, STATE_DIM

from .features import DX_COLUMNS, INPUT_DIM, N_SLOTS, Normalizer


@dataclass(frozen=True)
class PredictorConfig:
    """Architecture of the predictor."""

    cell: str = "gru"
    """Recurrent cell: ``gru`` or ``lstm``."""
    hidden: int = 64
    """Hidden units per layer."""
    layers: int = 1
    """Stacked recurrent layers."""
    history: int = 10
    """History steps h fed to the encoder."""
    horizon: int = 5
    """Future steps k predicted."""

    def __post_init__(self) -> None:
        from safelane.rl.errors import ConfigError

        if self.cell not in ("gru", "lstm"):
            raise ConfigError(f"cell must be gru or lstm, got {self.cell!r}")
        for name in ("hidden", "layers", "history", "horizon"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")


class StatePredictor(nn.Module):
    """Predict ``s_{t+1..t+k}`` from ``(s_{t-h+1..t}, a_{t-h+1..t})``.

    Args:
        config: the architecture.
        normalizer: training-split statistics (mean/std of states and of deltas).
        sensing_range_m: distance beyond which a slot is empty (for the presence bits).
    """

    def __init__(self, config: PredictorConfig, normalizer: Normalizer,
                 sensing_range_m: float = 120.0) -> None:
        super().__init__()
        self.config = config
        rnn = nn.GRU if config.cell == "gru" else nn.LSTM
        self.encoder = rnn(INPUT_DIM, config.hidden, config.layers, batch_first=True)
        self.head = nn.Linear(config.hidden, config.horizon * STATE_DIM)
        self.register_buffer("state_mean", torch.as_tensor(normalizer.state_mean))
        self.register_buffer("state_std", torch.as_tensor(normalizer.state_std))
        self.register_buffer("delta_std", torch.as_tensor(normalizer.delta_std))
        self.register_buffer("dx_index", torch.tensor(DX_COLUMNS))
        self.sensing_range_m = float(sensing_range_m)

    def features(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``(n, h, INPUT_DIM)`` encoder inputs."""
        norm = (states - self.state_mean) / self.state_std
        present = (states.index_select(-1, self.dx_index).abs() < self.sensing_range_m).to(states.dtype)
        onehot = nn.functional.one_hot(actions.clamp(0, N_ACTIONS - 1).long(), N_ACTIONS).to(states.dtype)
        return torch.cat([norm, present, onehot], dim=-1)

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predicted physical states ``(n, k, 20)`` for ``states (n, h, 20)`` and ``actions (n, h)``."""
        return self.denormalize(states, self.normalized_deltas(states, actions))

    def normalized_deltas(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The head's raw output ``(n, k, 20)`` (the quantity the loss compares)."""
        out, _ = self.encoder(self.features(states, actions))
        return self.head(out[:, -1]).view(-1, self.config.horizon, STATE_DIM)

    def denormalize(self, states: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
        """Physical states from normalized deltas relative to the last history state."""
        return states[:, -1:, :] + deltas * self.delta_std


assert N_SLOTS == len(DX_COLUMNS)
