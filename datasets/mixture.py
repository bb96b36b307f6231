"""What a derived version is a mixture of: every source's policy, ε and command, with its episodes.

A collected (or imported) version is one component: its own policy, exploration ε, command and policy
hashes. A version made by ``filter``/``split``/``compact``/``merge`` records ``mixture`` in its
provenance: the components of its sources, each with the episode ids it holds in *this* version (as
``[start, stop)`` runs, shifted as a merge shifted them), its episodes, transitions and share of the
transitions. So the record stays true through any chain of derivations (a filter of a merge counts what
the filter kept), every episode can be traced to the policy that drove it
(:func:`component_of_episodes`), and ``datasets show``, the card and the exports say what the data are
a mixture of.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only
    from .ids import DatasetId
    from .store import DatasetStore

IDENTITY = ("policy", "epsilon", "command", "policy_checkpoint_sha256", "policy_code_sha256")
"""What tells one component's behaviour from another's (besides the version it was collected as)."""


def to_runs(ids: np.ndarray) -> list[list[int]]:
    """Sorted unique ids as ``[start, stop)`` runs.

    >>> to_runs(np.array([0, 1, 2, 5, 7, 8]))
    [[0, 3], [5, 6], [7, 9]]
    """
    ids = np.unique(np.asarray(ids, dtype=np.int64))
    if len(ids) == 0:
        return []
    breaks = np.flatnonzero(np.diff(ids) != 1) + 1
    starts, stops = ids[np.r_[0, breaks]], ids[np.r_[breaks - 1, len(ids) - 1]] + 1
    return [[int(a), int(b)] for a, b in zip(starts, stops, strict=True)]


def from_runs(runs: list[list[int]]) -> np.ndarray:
    """The ids of ``[start, stop)`` runs (the inverse of :func:`to_runs`)."""
    parts = [np.arange(int(a), int(b), dtype=np.int64) for a, b in runs]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def collected_component(ident: str, provenance: dict[str, Any]) -> dict[str, Any]:
    """The one component of a collected or imported version (its behaviour, without episodes)."""
    config = provenance.get("config") if isinstance(provenance.get("config"), dict) else {}
    policy = provenance.get("policy")
    epsilon = 1.0 if policy == "random" else config.get("epsilon")
    return {"source": ident, "policy": policy, "epsilon": epsilon,
            "command": provenance.get("command") or None,
            "policy_checkpoint_sha256": provenance.get("policy_checkpoint_sha256"),
            "policy_code_sha256": provenance.get("policy_code_sha256")}


def components(store: DatasetStore, ident: DatasetId | str) -> list[dict[str, Any]]:
    """The components of version ``ident``, each with ``episode_ids`` (runs) as this version holds them.

    A derived version's are those it recorded; a collected one extending a parent holds the parent's
    components (its files) and then its own, for the episodes it added.
    """
    manifest = store.manifest(ident)
    if "mixture" in manifest.provenance:
        recorded = parts_of(manifest.provenance)
        if not recorded:
            from .errors import StoreError

            raise StoreError(f"{manifest.id}: its provenance's mixture is not a list of components with "
                             "[start, stop) episode-id runs (edited or corrupt)")
        return [dict(c) for c in recorded]
    ids = store.episodes(ident).column("episode_id").to_numpy()
    inherited = components(store, manifest.parents[0]) if manifest.parents else []
    own = np.setdiff1d(ids, np.concatenate([from_runs(c["episode_ids"]) for c in inherited])
                       if inherited else np.zeros(0, dtype=np.int64))
    return [*inherited, {**collected_component(str(manifest.id), manifest.provenance),
                         "episode_ids": to_runs(own)}]


def parts_of(provenance: dict[str, Any]) -> list[dict[str, Any]]:
    """The ``mixture`` a provenance records, or [] where it records none or one that is malformed.

    A component must be an object whose ``episode_ids`` are ``[start, stop)`` integer runs and whose
    counts, share and ε (where present) are numbers.
    """
    recorded = provenance.get("mixture")
    if not isinstance(recorded, list):
        return []
    for c in recorded:
        runs = c.get("episode_ids") if isinstance(c, dict) else None
        if not isinstance(runs, list) or not all(
                isinstance(r, list) and len(r) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                             for x in r) and r[0] <= r[1] for r in runs):
            return []
        if not all(isinstance(c.get(k, 0), int | float) and not isinstance(c.get(k, 0), bool)
                   for k in ("episodes", "transitions", "share")) or \
                not (c.get("epsilon") is None or isinstance(c.get("epsilon"), int | float)):
            return []
    return recorded


def shifted(parts: list[dict[str, Any]], shift: int) -> list[dict[str, Any]]:
    """``parts`` with their episode ids moved by ``shift`` (a merge's renumbering)."""
    return [{**c, "episode_ids": [[a + shift, b + shift] for a, b in c["episode_ids"]]} for c in parts]


def restricted(parts: list[dict[str, Any]], ids: np.ndarray, lengths: np.ndarray) -> list[dict[str, Any]]:
    """The components of a version holding episodes ``ids`` of ``lengths`` transitions: counts and shares.

    A component none of whose episodes are left is dropped.
    """
    ids, lengths = np.asarray(ids, dtype=np.int64), np.asarray(lengths, dtype=np.int64)
    total = int(lengths.sum())
    owner = component_of_episodes(parts, ids)
    out = []
    for i, component in enumerate(parts):
        held = owner == i
        if not held.any():
            continue
        rows = int(lengths[held].sum())
        out.append({**{k: component.get(k) for k in ("source", *IDENTITY)},
                    "episodes": int(held.sum()), "transitions": rows,
                    "share": round(rows / total, 6) if total else 0.0, "episode_ids": to_runs(ids[held])})
    return out


def whole_policy(parts: list[dict[str, Any]]) -> str | None:
    """The version's policy: the one its components share, else ``mixture``."""
    policies = {c.get("policy") for c in parts}
    return policies.pop() if len(policies) == 1 else "mixture"


def is_mixture(parts: list[dict[str, Any]]) -> bool:
    """Whether the components differ in behaviour (policy, ε, command or policy hashes)."""
    return len({tuple(str(c.get(k)) for k in IDENTITY) for c in parts}) > 1


def summary(parts: list[dict[str, Any]]) -> str:
    """One line: each component's policy, ε, share and episodes, and the version it was collected as.

    >>> summary([{"source": "a@v1", "policy": "rule", "epsilon": 0.0, "share": 0.4, "episodes": 4},
    ...          {"source": "b@v1", "policy": "rule", "epsilon": 0.3, "share": 0.6, "episodes": 6}])
    'rule ε=0 40.0% (4 episodes, a@v1); rule ε=0.3 60.0% (6 episodes, b@v1)'
    """
    def one(c: dict[str, Any]) -> str:
        epsilon = c.get("epsilon")
        eps = "" if epsilon is None else f" ε={float(epsilon):g}"
        share = 100 * float(c.get("share", 0))
        return f"{c.get('policy')}{eps} {share:.1f}% ({c.get('episodes')} episodes, {c.get('source')})"
    return "; ".join(one(c) for c in parts)


def component_of_episodes(parts: list[dict[str, Any]], episode_ids: np.ndarray) -> np.ndarray:
    """The index in ``parts`` of each episode's component (-1 for an id none holds)."""
    episode_ids = np.asarray(episode_ids, dtype=np.int64)
    out = np.full(len(episode_ids), -1, dtype=np.int64)
    for i, component in enumerate(parts):
        out[np.isin(episode_ids, from_runs(component["episode_ids"]))] = i
    return out
