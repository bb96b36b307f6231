"""Counterfactual labels and propensities (``collect --counterfactual oracle:N``, ``--propensity``): equal to
the oracle source's estimates, beside unchanged transitions, through every lifecycle command, the store
copies and the exports, and bad input refused in one line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from safelane.core.errors import ConfigError
from safelane.datasets.lifecycle import compact_version, filter_version, merge_versions, split_version
from safelane.datasets.schema import COUNTERFACTUAL_COLUMNS
from safelane.datasets.store import DatasetStore
from safelane.datasets.transfer import copy_version
from safelane.datasets.validate import validate
from safelane.rl.agent.oracle import Oracle
from safelane.rl.agent.rollout import ORACLE_KEY_STRIDE, CounterfactualLabeller, record_episodes
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.rl.highway.policies import RulePolicy
from safelane.rl.highway.sim import HighwaySim
from safelane.shield.query import RiskQuery, all_candidates
from safelane.shield.sources.oracle import OracleRisk
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect

from ..rl.agent.test_oracle import CFG, EMPTY, scene_sim
from ..shield.test_sources import CUT_IN, scene_query

RULE = {"episodes": 6, "policy": "rule", "num_envs": 3}
LABELLED = {"counterfactual": "oracle:2", "counterfactual_every": 2, "propensity": True, "epsilon": 0.3}


def labeller(samples: int = 8, every: int = 1) -> CounterfactualLabeller:
    rule = HandcraftedSafety(CFG, 0.0)
    return CounterfactualLabeller(Oracle(RulePolicy(CFG), samples, 5, 0, rule), rule, every)


def test_labels_of_a_certain_cut_in_and_an_empty_road_equal_the_oracle_source():
    sim = scene_sim(CUT_IN, EMPTY)
    q = scene_query(sim)
    labels = labeller().risks(sim, q.envs, q.keys, q.steps)
    source = OracleRisk(RulePolicy(CFG), 8, 5, 0, HandcraftedSafety(CFG, 0.0))
    np.testing.assert_array_equal(labels, source.risk(q, all_candidates(2)))
    assert (labels[0] == 1.0).all() and (labels[1] == 0.0).all()


def test_recorded_labels_are_the_oracles_for_the_same_state_seed_and_candidate():
    """Step 0 of every episode is the reset state of its seed: a fresh simulator gives the same estimate."""
    lab = labeller(samples=4, every=3)
    episodes = record_episodes(RulePolicy(CFG), 4, CFG, 2, 10, shield=HandcraftedSafety(CFG, 0.0),
                               counterfactual=lab, propensity=True)
    sim = HighwaySim(2, CFG)
    sim.reset(seeds=[10, 11])
    states = sim.current()[1]
    keys = (10 + np.arange(2)) * ORACLE_KEY_STRIDE
    zeros = np.zeros((2, 1), np.int64)
    query = RiskQuery(states[:, None], zeros, sim, np.arange(2), keys, zeros[:, 0])
    want = OracleRisk(RulePolicy(CFG), 4, 5, 0, HandcraftedSafety(CFG, 0.0)).risk(query, all_candidates(2))
    first = [e for e in episodes if e.env == 0][0], [e for e in episodes if e.env == 1][0]
    np.testing.assert_array_equal(np.stack([e.cf_risk[0] for e in first]), want)
    np.testing.assert_array_equal(np.stack([e.cf_allowed[0] for e in first]), lab.allowed(states))
    for e in episodes:  # every third step labelled, the others NaN in all 8 candidates
        steps = np.arange(len(e.reward))
        assert np.isnan(e.cf_risk[steps % 3 != 0]).all() and not np.isnan(e.cf_risk[steps % 3 == 0]).any()
        assert np.isin(e.policy_prob, [1.0]).all()  # the rule without exploration chooses for sure


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = DatasetStore(tmp_path_factory.mktemp("cf") / "store")
    collect(CollectConfig("plain", **RULE, epsilon=0.3), store, progress=False)
    collect(CollectConfig("cf", **RULE, **LABELLED), store, progress=False)
    collect(CollectConfig("cf2", **{**RULE, "seed": 100}, **LABELLED), store, progress=False)
    return store


def test_the_labels_add_columns_and_change_no_transition(store):
    labelled = store.read_table("cf@v1")
    plain = store.read_table("plain@v1")
    assert labelled.drop_columns([*COUNTERFACTUAL_COLUMNS, "policy_prob"]).equals(plain)
    cols = store.read_arrays("cf@v1", ("cf_risk", "cf_allowed", "policy_prob", "step"))
    assert cols["cf_risk"].shape == (labelled.num_rows, 8) and cols["cf_allowed"].dtype == bool
    even = cols["step"] % 2 == 0
    labelled = cols["cf_risk"][even]
    assert np.isnan(cols["cf_risk"][~even]).all() and ((labelled >= 0) & (labelled <= 1)).all()
    np.testing.assert_allclose(np.unique(cols["policy_prob"]), [0.3 / 8, 0.7 + 0.3 / 8], rtol=1e-6)
    provenance = store.manifest("cf@v1").provenance
    assert provenance["counterfactual"]["samples"] == 2 and provenance["counterfactual"]["every"] == 2
    assert provenance["propensity"] == {"epsilon": 0.3}
    assert validate(store, "cf@v1") == []


def _same_columns(store, a: str, b: str) -> None:
    ta, tb = (store.read_table(v) for v in (a, b))
    for name in (*COUNTERFACTUAL_COLUMNS, "policy_prob"):
        assert name in tb.schema.names, (b, name)
    keep = np.isin(ta.column("episode_id").to_numpy(), tb.column("episode_id").to_numpy())
    got = np.stack(tb.column("cf_risk").to_numpy(zero_copy_only=False))
    want = np.stack(ta.column("cf_risk").to_numpy(zero_copy_only=False))[keep]
    np.testing.assert_array_equal(np.sort(got, axis=0), np.sort(want, axis=0))


def test_the_columns_survive_every_lifecycle_command_and_a_copy(store, tmp_path):
    derived = [filter_version(store, "cf@v1", "episode_id < 3", as_name="cf-f"),
               *split_version(store, "cf@v1", (0.5, 0.5), 0, "cf-s"),
               compact_version(store, "cf@v1", 0.001, as_name="cf-c")]
    for v in derived:
        _same_columns(store, "cf@v1", v)
        assert validate(store, v) == [], v
    merged = merge_versions(store, ["cf@v1", "cf2@v1"], "cf-m")
    assert validate(store, merged) == []
    assert store.read_table(merged).num_rows == store.read_table("cf@v1").num_rows + \
        store.read_table("cf2@v1").num_rows
    other = DatasetStore(tmp_path / "other")
    copy_version(store, other, "cf@v1")
    assert other.manifest("cf@v1").files == store.manifest("cf@v1").files and validate(other, "cf@v1") == []
    _same_columns(other, "cf@v1", "cf@v1")


def test_a_labelled_and_an_unlabelled_version_do_not_merge(store):
    with pytest.raises(ConfigError, match="counterfactual columns"):
        merge_versions(store, ["cf@v1", "plain@v1"], "mixed")


def test_a_child_must_record_its_parents_labels(store):
    with pytest.raises(ConfigError, match="has counterfactual columns"):
        collect(CollectConfig("cf", **RULE, parent="cf@v1", epsilon=0.3, propensity=True), store,
                progress=False)


def test_the_exports_carry_the_labels_in_their_infos(store, tmp_path):
    h5py = pytest.importorskip("h5py")
    from safelane.datasets.exports import export_d4rl, export_minari

    _, n = export_d4rl(store, "cf@v1", tmp_path / "cf.hdf5")
    with h5py.File(tmp_path / "cf.hdf5") as f:
        assert f["infos/cf_risk"].shape == (n, 8) and f["infos/cf_allowed"].dtype == bool
        assert f["infos/policy_prob"].shape == (n,)
    minari = pytest.importorskip("minari")
    export_minari(store, "cf@v1", tmp_path / "minari")
    import os

    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path / "minari")
    try:
        dataset = minari.load_dataset("safelane/cf-v1")
        episode = next(iter(dataset.iterate_episodes()))
        assert episode.infos["cf_risk"].shape == (len(episode.actions) + 1, 8)
    finally:
        del os.environ["MINARI_DATASETS_PATH"]


def test_the_window_dataset_and_the_card_carry_them(store):
    from safelane.datasets.card import card_markdown
    from safelane.predictor.torch_data import WindowDataset

    data = WindowDataset("cf@v1", history=2, horizon=2, store=str(store.location))
    assert data.action_labels.shape == (len(data), 8)
    assert WindowDataset("plain@v1", history=2, horizon=2, store=str(store.location)).action_labels is None
    from safelane.datasets.access import open_dataset
    from safelane.predictor.torch_data import StreamingWindowDataset

    frame = open_dataset("cf@v1", store=str(store.location)).to_pandas()
    assert {"cf_risk", "cf_allowed", "policy_prob"} <= set(frame.columns)
    streamed = StreamingWindowDataset("cf@v1", history=2, horizon=2, store=str(store.location))
    assert sum(1 for _ in streamed) > 0
    from safelane.datasets.episodes import index_summary

    card = card_markdown(store.manifest("cf@v1"), ["cf@v1"], index_summary(store.episodes("cf@v1")), [])
    assert "`cf_risk`" in card and "`policy_prob`" in card and "counterfactual columns" in card


@pytest.mark.parametrize("risk", [1.5, -0.1])
def test_tampered_labels_are_found(store, tmp_path, risk):
    import pyarrow as pa

    table = store.read_table("cf@v1")
    values = np.stack(table.column("cf_risk").to_numpy(zero_copy_only=False)).astype(np.float32)
    values[0, 3] = risk
    column = pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), 8)
    from safelane.datasets.validate import counterfactual_problems

    bad = table.set_column(table.schema.get_field_index("cf_risk"), "cf_risk", column)
    assert any("outside [0, 1]" in p for p in counterfactual_problems("f", bad))
    values[0, 3], values[0, 4] = 0.5, np.nan
    half = table.set_column(table.schema.get_field_index("cf_risk"), "cf_risk",
                            pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), 8))
    assert any("NaN in some" in p for p in counterfactual_problems("f", half))


@pytest.mark.parametrize("args, message", [
    (["--counterfactual", "oracle:0"], "counterfactual labels must be oracle:N"),
    (["--counterfactual", "risk:3"], "counterfactual labels must be oracle:N"),
    (["--counterfactual", "oracle:2", "--oracle-horizon", "0"], "oracle_horizon must be in 1..50"),
    (["--counterfactual", "oracle:2", "--oracle-horizon", "51"], "oracle_horizon must be in 1..50"),
    (["--counterfactual", "oracle:2", "--counterfactual-every", "0"], "counterfactual_every"),
])
def test_bad_labelling_is_refused_in_one_line(tmp_path, args, message):
    out = subprocess.run([sys.executable, "-m", "safelane.cli", "collect", "--policy", "rule", "--dataset",
                          "x", "--episodes", "2", "--store", str(tmp_path / "s"), "--no-progress", *args],
                         capture_output=True, text=True)
    lines = out.stderr.strip().splitlines()
    assert out.returncode != 0 and message in out.stderr and len(lines) == 1, out.stderr
    assert not (tmp_path / "s" / "x").exists()


def test_datasets_show_lists_the_groups(store):
    from ..conftest import run_cli

    out = run_cli("datasets", "show", "cf@v1", "--store", store.location)
    assert out.returncode == 0, out.stderr
    assert "counterfactual every 2" in out.stdout and "propensity epsilon 0.3" in out.stdout
