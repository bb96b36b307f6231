"""Provenance through merges: a three-way merge of three behaviours, its lineage, card and exports."""

import json
from pathlib import Path

import numpy as np
import pytest

import safelane
from safelane.datasets import mixture
from safelane.datasets.lifecycle import filter_version, merge_versions

from ..conftest import run_cli


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("mixture") / "store")
    runs = [("rules", "--policy", "rule", "--episodes", "6", "--seed", "0"),
            ("eps", "--policy", "rule", "--epsilon", "0.3", "--episodes", "9", "--seed", "100"),
            ("rnd", "--policy", "random", "--episodes", "3", "--seed", "200"),
            ("rnd", "--policy", "random", "--episodes", "3", "--seed", "300", "--parent", "rnd@v1")]
    for name, *args in runs:
        r = run_cli("collect", "--dataset", name, "--num-envs", "3", "--store", root, "--no-progress", *args)
        assert r.returncode == 0, r.stderr
    return safelane.open_store(root)


def seeds_of(store, ident):
    index = store.episodes(ident)
    return dict(zip(index.column("episode_id").to_pylist(), index.column("seed").to_pylist(), strict=True))


@pytest.fixture(scope="module")
def merged(store):
    late = filter_version(store, "eps@v1", "episode_id >= 3", as_name="eps-late")  # 6 of its 9
    return merge_versions(store, ["rules@v1", late, "rnd@v2"], "mixed")


def test_a_three_way_merge_records_each_behaviour_its_episodes_and_shares(store, merged):
    calm = store.manifest(merged).provenance["operation"]["sources"][1]
    parts = store.manifest(merged).provenance["mixture"]
    assert [(c["policy"], c["epsilon"], c["source"]) for c in parts] == \
        [("rule", 0.0, "rules@v1"), ("rule", 0.3, "eps@v1"), ("random", 1.0, "rnd@v1"),
         ("random", 1.0, "rnd@v2")]
    assert parts[1]["command"].startswith("safelane collect") and "--epsilon 0.3" in parts[1]["command"]
    index = store.episodes(merged)
    lengths = dict(zip(index.column("episode_id").to_pylist(), index.column("length").to_pylist(),
                       strict=True))
    assert sum(c["episodes"] for c in parts) == len(lengths) == store.manifest(merged).episodes
    assert sum(c["transitions"] for c in parts) == store.manifest(merged).rows
    assert sum(c["share"] for c in parts) == pytest.approx(1.0, abs=1e-5)
    assert parts[1]["episodes"] == store.manifest(calm).episodes  # what the filter kept, not eps's 9
    # every episode traced to its behaviour: by its simulator seed, which survives the derivations
    merged_seeds = seeds_of(store, merged)
    owner = mixture.component_of_episodes(parts, np.array(sorted(merged_seeds)))
    origin = {**{s: 0 for s in seeds_of(store, "rules@v1").values()},
              **{s: 1 for s in seeds_of(store, "eps@v1").values()},
              **{s: 2 for s in seeds_of(store, "rnd@v1").values()}}
    origin |= {s: 3 for s in seeds_of(store, "rnd@v2").values() if s not in origin}
    assert owner.tolist() == [origin[merged_seeds[e]] for e in sorted(merged_seeds)]
    prov = store.manifest(merged).provenance
    assert prov["policy"] == "mixture" and "config" not in prov and "seed" not in prov
    # a filter of the merge counts what it kept of each
    again = filter_version(store, merged, "episode_id >= 4", as_name="mixed-part")  # 2 of rules' 6
    kept = store.manifest(again).provenance["mixture"]
    assert sum(c["episodes"] for c in kept) == store.manifest(again).episodes
    assert [c["episodes"] for c in kept] == [2, *(c["episodes"] for c in parts[1:])]


def test_show_the_card_and_the_exports_say_what_the_mixture_is(store, merged, tmp_path, monkeypatch):
    ident, version = merged, int(merged.rpartition("@v")[2])
    r = run_cli("datasets", "show", ident, "--store", store.root)
    assert r.returncode == 0, r.stderr
    lines = {line.split()[0]: line for line in r.stdout.splitlines()[1:]}
    calm = store.manifest(ident).provenance["operation"]["sources"][1]
    assert lines["lineage"] == f"  lineage  {ident} <- (rules@v1; {calm} <- eps@v1; rnd@v2 <- rnd@v1)"
    assert "  policy   mixture" in r.stdout and "parents" not in lines
    assert "rule ε=0 " in lines["mixture"] and "rule ε=0.3 " in lines["mixture"] and "random ε=1 " in \
        lines["mixture"]
    assert store.lineage(ident) == [ident, "rules@v1", calm, "rnd@v2", "eps@v1", "rnd@v1"]  # every ancestor
    card = (Path(store.root) / "mixed" / f"README-v{version}.md").read_text()
    assert "a mixture of 4 behaviours" in card and "`rule` ε=0.3" in card and "`random` ε=1.0" in card
    assert f"`{ident} <- (rules@v1; {calm} <- eps@v1; rnd@v2 <- rnd@v1)`" in card
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "m.hdf5"
    assert run_cli("datasets", "export", ident, "--format", "d4rl-hdf5", "--out", path, "--store",
                   store.root).returncode == 0
    with h5py.File(path) as f:
        assert "rule ε=0.3" in f.attrs["mixture"]
        assert json.loads(f.attrs["provenance"])["mixture"][2]["policy"] == "random"
    minari = pytest.importorskip("minari")
    assert run_cli("datasets", "export", ident, "--format", "minari", "--out", tmp_path / "mn", "--store",
                   store.root).returncode == 0
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "mn"))
    loaded = minari.load_dataset(f"safelane/mixed-v{version}")
    metadata = loaded.storage.metadata
    assert metadata["algorithm_name"] == "mixture" and "a mixture: rule ε=0 " in metadata["description"]


def test_merge_takes_two_or_more_and_refuses_one_or_a_repeat(store):
    r = run_cli("datasets", "merge", "rules@v1", "--as", "x", "--store", store.root)
    assert r.returncode == 2 and "merge needs two or more versions, got 1" in r.stderr
    r = run_cli("datasets", "merge", "rules@v1", "eps@v1", "rules", "--as", "x", "--store", store.root)
    assert r.returncode == 2 and "rules@v1 named twice" in r.stderr and store.versions("x") == []
    r = run_cli("datasets", "merge", "rules@v1", "eps@v1", "rnd@v1", "--as", "three", "--store", store.root)
    assert r.returncode == 0, r.stderr
    assert store.manifest("three@v1").episodes == 6 + 9 + 3


def test_a_tampered_mixture_is_refused_in_one_line_and_shown_without_it(store, merged):
    import shutil

    from safelane.datasets.errors import StoreError

    root = Path(store.root)
    copy = root.parent / "tampered"
    shutil.copytree(root, copy)
    version = int(merged.rpartition("@v")[2])
    path = copy / "mixed" / "manifests" / f"v{version}.json"
    record = json.loads(path.read_text())
    record["provenance"]["mixture"][0]["episode_ids"] = [["x", 3]]
    path.write_text(json.dumps(record, indent=1))
    tampered = safelane.open_store(str(copy))
    with pytest.raises(StoreError, match="mixture is not a list of components"):
        filter_version(tampered, merged, "episode_id >= 0", as_name="again")
    r = run_cli("datasets", "show", merged, "--store", str(copy))
    assert r.returncode == 0 and not [ln for ln in r.stdout.splitlines() if ln.startswith("  mixture")]
    good = store.manifest(merged).provenance
    assert mixture.parts_of(good) == good["mixture"]
    for bad in ([{"episode_ids": [[3, 1]]}], [{"episode_ids": [[0, 2]], "share": "half"}], "all", [3],
                [{"episode_ids": [[0, 2]], "epsilon": "some"}]):
        assert mixture.parts_of({"mixture": bad}) == []
