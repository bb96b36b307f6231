"""A thin LightningModule and LightningDataModule around :class:`StatePredictor`.

The data module holds the episode-aware windows of :mod:`safelane.datasets.windows` in memory (or,
for a version larger than memory, :class:`StreamDataModule` reads them from its row groups) and
serves batches by slicing a seeded permutation (no per-sample collate, ``num_workers=0``: the model is
tiny and per-step overhead would dominate on a 2-core CPU). The loss is a smooth-L1 (Huber) error of the
normalized residuals over comparable features only (a slot empty at time t or at t + j is masked out),
plus, for a predictor with a risk head, the binary cross-entropy of its violation probabilities.
"""

from __future__ import annotations

import lightning as L
import numpy as np
import torch

from safelane.core.definitions import N_ACTIONS
from safelane.datasets.windows import SequenceWindows
from safelane.rl.highway.safety_rule import front_margin

from .features import DV_COLUMNS, DX_COLUMNS
from .model import StatePredictor


class WindowBatches:
    """An iterable of ``(states, actions, targets)`` tensors over some windows, reshuffled each pass.

    Windows are gathered from the packed episode arrays one batch at a time (one numpy fancy-index per
    batch), so memory stays at the size of the dataset rather than h + k copies of it.
    """

    def __init__(self, windows: SequenceWindows, index: np.ndarray, batch_size: int, shuffle: bool,
                 seed: int, action_labels: np.ndarray | None = None) -> None:
        self.windows, self.index, self.action_labels = windows, np.asarray(index), action_labels
        self.batch_size, self.shuffle = batch_size, shuffle
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return (len(self.index) + self.batch_size - 1) // self.batch_size

    def __iter__(self):
        order = self.rng.permutation(self.index) if self.shuffle else self.index
        for start in range(0, len(order), self.batch_size):
            chosen = order[start:start + self.batch_size]
            batch = self.windows.get(chosen)
            tensors = (torch.from_numpy(batch.states), torch.from_numpy(batch.actions),
                       torch.from_numpy(batch.targets))
            if self.action_labels is not None:  # (n, 8) per-action labels, NaN where none
                tensors += (torch.from_numpy(self.action_labels[chosen]),)
            yield tensors


def shard_by_episode(window_episode: np.ndarray, index: np.ndarray, world: int, rank: int) -> np.ndarray:
    """Rank ``rank``'s share of windows ``index``: those of every ``world``-th episode.

    Each share is cut to the length of the smallest, so every rank takes the same number of steps
    (ddp needs it).

    >>> shard_by_episode(np.array([0, 0, 1, 1, 1, 2]), np.arange(6), 2, 1)
    array([2, 3, 4])
    """
    if world == 1:
        return index
    episodes = np.unique(window_episode[index])
    shares = [index[np.isin(window_episode[index], episodes[r::world])] for r in range(world)]
    return shares[rank][:min(len(s) for s in shares)]


class WindowDataModule(L.LightningDataModule):
    """Train/val/test windows of one dataset version (split by episode)."""

    def __init__(self, windows: SequenceWindows, split: tuple[np.ndarray, np.ndarray, np.ndarray],
                 batch_size: int = 512, seed: int = 0, action_labels: np.ndarray | None = None) -> None:
        super().__init__()
        self.windows, self.split, self.batch_size, self.seed = windows, split, batch_size, seed
        self.action_labels = action_labels
        """``(windows, 8)`` float32 per-action labels (NaN where none), for a per-action head."""

    def train_dataloader(self):
        """Shuffled training batches (of this rank's episodes under ddp)."""
        trainer = self.trainer
        world, rank = (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)
        index = shard_by_episode(self.windows.window_episode, self.split[0], world, rank)
        return WindowBatches(self.windows, index, self.batch_size, True, self.seed + rank, self.action_labels)

    def val_dataloader(self):
        """Validation batches in order (every rank validates every window: one val_loss for all)."""
        return WindowBatches(self.windows, self.split[1], self.batch_size, False, self.seed,
                             self.action_labels)

    def test_dataloader(self):
        """Test batches in order."""
        return WindowBatches(self.windows, self.split[2], self.batch_size, False, self.seed,
                             self.action_labels)


class StreamDataModule(L.LightningDataModule):
    """Train/val windows of a version streamed from its row groups (split by episode; one process).

    Args:
        stream: a :class:`~safelane.datasets.streaming.StreamingWindows`.
        split: episode ids of train, val and test.
    """

    def __init__(self, stream, split: tuple[np.ndarray, np.ndarray, np.ndarray], batch_size: int = 512,
                 seed: int = 0) -> None:
        super().__init__()
        self.stream, self.split, self.batch_size, self.seed = stream, split, batch_size, seed

    def train_dataloader(self):
        """Batches from a few row groups at a time, the groups and the windows in a seeded order."""
        return _Tensors(self.stream.batches(self.split[0], self.batch_size, True, self.seed))

    def val_dataloader(self):
        """Validation batches in file order."""
        return _Tensors(self.stream.batches(self.split[1], self.batch_size, False, self.seed))


class _Tensors:
    """Batches of numpy windows as ``(states, actions, targets)`` tensors (``len`` kept)."""

    def __init__(self, batches) -> None:
        self.batches = batches

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self):
        for batch in self.batches:
            yield torch.from_numpy(batch.states), torch.from_numpy(batch.actions), \
                torch.from_numpy(batch.targets)


class PredictorModule(L.LightningModule):
    """Masked, robust residual regression for :class:`StatePredictor`.

    Args:
        model: the predictor.
        lr: Adam learning rate.
        huber_beta: where the smooth-L1 loss turns from quadratic to linear, in normalized units. The
            residuals are heavy-tailed (a slot that changes vehicle jumps by tens of metres), and a
            squared loss would make the model hedge toward those jumps and lose on typical windows.
    """

    def __init__(self, model: StatePredictor, lr: float = 1e-3, huber_beta: float = 0.01,
                 risk_weight: float = 1.0, risk_rule: tuple[float, float] | None = None) -> None:
        super().__init__()
        self.model, self.lr, self.huber_beta = model, lr, huber_beta
        self.risk_weight, self.risk_rule = risk_weight, risk_rule
        if model.risk_head is not None and risk_rule is None:
            raise ValueError("a risk head needs the rule it predicts (front time gap [s], gap [m])")

    def losses(self, states: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor,
               action_labels: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The parts of the loss of a batch.

        ``state``: smooth-L1 (Huber) error of the normalized deltas over comparable features;
        ``risk`` (with a risk head): binary cross-entropy of the violation probabilities against the
        labels of the true future; with K > 1 trajectories, ``mode`` and ``scale`` as well
        (:meth:`_mode_losses`); ``total``: their sum, the risk term weighted by ``risk_weight``.

        The cross-entropy is not re-weighted for the rare violations: it is a proper scoring rule, so
        the probabilities stay calibrated (the report's ECE); AUPRC, not the loss, handles the
        imbalance.
        """
        m = self.model
        code = m.encode(states, actions)
        want = (targets - m.extrapolate(states)) / m.delta_std
        mask = comparable(states[:, -1:, :], targets, m.dx_index, m.sensing_range_m)
        if m.mode_head is None:
            err = torch.nn.functional.smooth_l1_loss(m.deltas_from(code), want, reduction="none",
                                                     beta=self.huber_beta)
            out = {"state": (err * mask).sum() / mask.sum().clamp_min(1.0)}
        else:
            out = self._mode_losses(code, want, mask)
        out.setdefault("total", out["state"])
        if m.action_risk_head is not None:
            out["action_risk"] = self._action_risk_loss(states, actions, targets, action_labels)
            out["total"] = out["total"] + self.risk_weight * out["action_risk"]
        if m.risk_head is None:
            return out
        labels = violation_labels(targets, m.sensing_range_m, *self.risk_rule)
        out["risk"] = torch.nn.functional.binary_cross_entropy_with_logits(m.risk_logits(code), labels)
        out["total"] = out["total"] + self.risk_weight * out["risk"]
        return out

    def _action_risk_loss(self, states: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor,
                          action_labels: torch.Tensor | None) -> torch.Tensor:
        """Cross-entropy of the per-action head on every label a window has.

        A window with counterfactual labels has one (a probability) per candidate; one without has the
        executed action's outcome only (the rule failed in one of the k true future states).
        """
        m = self.model
        executed = violation_labels(targets, m.sensing_range_m, *self.risk_rule)[:, -1]
        labels = torch.full((len(states), N_ACTIONS), float("nan"), dtype=targets.dtype,
                            device=targets.device)
        if action_labels is not None:
            labels = action_labels.to(targets.dtype)
        unlabelled = torch.isnan(labels).all(dim=1)
        rows = torch.nonzero(unlabelled).squeeze(1)
        labels[rows, actions[rows, -1].long()] = executed[rows]
        known = ~torch.isnan(labels)
        logits = m.action_risk_logits(states, actions)
        return torch.nn.functional.binary_cross_entropy_with_logits(logits[known], labels[known])

    def _mode_losses(self, code: torch.Tensor, want: torch.Tensor, mask: torch.Tensor
                     ) -> dict[str, torch.Tensor]:
        """Winner-takes-all over K trajectories (MTP, Cui et al. 2019).

        ``state``: the Huber error of each window's best trajectory only; ``mode``: cross-entropy of
        the trajectory probabilities against that best one; ``scale``: Laplace NLL of the gap
        features around the best trajectory (its means held fixed), which teaches the scales.
        """
        m = self.model
        deltas = m.mode_deltas(code)                                                   # (n, K, k, 20)
        err = torch.nn.functional.smooth_l1_loss(deltas, want[:, None].expand_as(deltas), reduction="none",
                                                 beta=self.huber_beta)
        per_mode = (err * mask[:, None]).sum(dim=(2, 3))                               # (n, K)
        best = per_mode.argmin(dim=1)
        rows = torch.arange(len(best), device=best.device)
        out = {"state": per_mode[rows, best].sum() / mask.sum().clamp_min(1.0),
               "mode": torch.nn.functional.cross_entropy(m.mode_logits(code), best)}
        gap_mask = mask[..., m.dx_index]
        log_b = m.mode_log_scales(code)[rows, best][..., None]                          # (n, k, 1)
        miss = (want[..., m.dx_index] - deltas[rows, best][..., m.dx_index].detach()).abs()
        out["scale"] = ((log_b + miss * torch.exp(-log_b)) * gap_mask).sum() / gap_mask.sum().clamp_min(1.0)
        out["total"] = out["state"] + out["mode"] + out["scale"]
        return out

    def loss(self, states: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """The total loss of a batch (see :meth:`losses`)."""
        return self.losses(states, actions, targets)["total"]

    def _log(self, split: str, batch, prog_bar: bool) -> torch.Tensor:
        parts = self.losses(*batch)
        self.log(f"{split}_loss", parts["total"], prog_bar=prog_bar, batch_size=len(batch[0]))
        if len(parts) > 2:
            for name in sorted(parts.keys() - {"total"}):
                self.log(f"{split}_{name}_loss", parts[name], batch_size=len(batch[0]))
        return parts["total"]

    def training_step(self, batch, batch_idx):
        """Loss of one training batch (logged as train_loss, and its parts with a risk head).

        Its mean over the epoch is logged too, as ``train_epoch_loss`` (one point per epoch, beside
        ``val_loss``, however few batches an epoch has).
        """
        loss = self._log("train", batch, True)
        self.log("train_epoch_loss", loss, on_step=False, on_epoch=True, batch_size=len(batch[0]))
        return loss

    def validation_step(self, batch, batch_idx):
        """Log val_loss (ModelCheckpoint and EarlyStopping watch it)."""
        self._log("val", batch, True)

    def test_step(self, batch, batch_idx):
        """Log test_loss."""
        self._log("test", batch, False)

    def configure_optimizers(self):
        """Adam on the model's parameters."""
        return torch.optim.Adam(self.model.parameters(), lr=self.lr)


def violation_labels(targets: torch.Tensor, sensing_range_m: float, front_time_s: float, front_gap_m: float
                     ) -> torch.Tensor:
    """``(n, k + 1)`` float labels: the static rule fails at step j, then at any step.

    The torch twin of ``safety_rule.static_violation`` (the front slot of the ego lane).
    """
    dx, dv = targets[..., DX_COLUMNS[1]], targets[..., DV_COLUMNS[1]]
    at_step = (dx < sensing_range_m) & (front_margin(dx, dv, front_time_s, front_gap_m) <= 0)
    return torch.cat([at_step, at_step.any(dim=-1, keepdim=True)], dim=-1).to(targets.dtype)


def comparable(last: torch.Tensor, targets: torch.Tensor, dx_index: torch.Tensor,
               sensing_range_m: float) -> torch.Tensor:
    """Float mask ``(n, k, 20)`` of comparable features (torch twin of ``metrics.comparable_mask``).

    Ego features always count; a slot's features count where it is occupied at t and at t + j.
    """
    occupied = (last.index_select(-1, dx_index).abs() < sensing_range_m) & \
               (targets.index_select(-1, dx_index).abs() < sensing_range_m)          # (n, k, 6)
    slots = occupied.repeat_interleave(3, dim=-1).to(targets.dtype)                 # (n, k, 18)
    ego = torch.ones_like(targets[..., :2])
    return torch.cat([ego, slots], dim=-1)


class LineProgressCallback(L.Callback):
    """Fit progress as one line every few seconds (:class:`~safelane.core.progress.LineProgress`).

    Used instead of Lightning's progress bar when stderr is not a terminal: the line counts training
    batches over all epochs and shows the epoch, the last training loss and the best validation loss.
    """

    def __init__(self) -> None:
        self.bar = None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Start counting the batches of every epoch."""
        from safelane.core.progress import LineProgress

        per_epoch = trainer.num_training_batches
        total = int(per_epoch * trainer.max_epochs) if np.isfinite(per_epoch) and trainer.max_epochs > 0 \
            else None
        self.bar = LineProgress(total, "fit-rnn", "batch")

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch,
                           batch_idx: int) -> None:
        """Count a batch; the line shows the epoch and the latest losses."""
        metrics = trainer.callback_metrics
        shown = {"epoch": trainer.current_epoch + 1}
        for name in ("train_loss", "val_loss"):
            if name in metrics:
                shown[name] = f"{float(metrics[name]):.4f}"
        self.bar.set_postfix(**shown)
        self.bar.update(1)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Print the last line."""
        if self.bar is not None:
            self.bar.close()
