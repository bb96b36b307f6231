"""Dataset cards and Croissant metadata: written at every publish, true to the data, loadable."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from safelane.datasets.lifecycle import filter_version
from safelane.datasets.store import DatasetStore
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect

mlcroissant = pytest.importorskip("mlcroissant")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> DatasetStore:
    store = DatasetStore(tmp_path_factory.mktemp("cards"))
    cfg = CollectConfig("roll", episodes=12, policy="rule", num_envs=4, episodes_per_shard=4, seed=2)
    collect(cfg, store, progress=False)
    filter_version(store, "roll@v1", "not collision")
    return store


@pytest.mark.parametrize("version", ["roll@v1", "roll-filtered@v1"])
def test_every_publish_writes_a_card_that_tells_the_truth(store, version):
    ident, m = store.resolve(version), store.manifest(version)
    card = (Path(store.root) / ident.name / f"README-v{ident.version}.md").read_text()
    assert card.startswith(f"# {version}\n") and f"{m.rows:,} transitions in {m.episodes:,} episodes" in card
    assert "**License:**" in card and "policy: `rule`" in card and "| `state` | float[] | m, m/s |" in card
    assert f"`{store.lineage_text(version)}`" in card
    for f in m.files:
        assert f.path in card
    if version == "roll-filtered@v1":
        assert "made by `datasets filter`" in card and "where=\"not collision\"" in card


@pytest.mark.parametrize("version", ["roll@v1", "roll-filtered@v1"])
def test_croissant_validates_and_loads_the_version(store, version):
    ident, m = store.resolve(version), store.manifest(version)
    path = Path(store.root) / ident.name / f"croissant-v{ident.version}.json"
    dataset = mlcroissant.Dataset(jsonld=str(path))      # raises on a validation error
    assert not dataset.metadata.issues.errors, dataset.metadata.issues.report()
    records = list(dataset.records("transitions"))
    assert len(records) == m.rows
    episodes = {r["transitions/episode_id"] for r in records}
    assert episodes == set(store.episodes(version).column("episode_id").to_pylist())
    assert len(records[0]["transitions/state"]) == 20


def test_the_cards_snippets_run(store):
    card = (Path(store.root) / "roll-filtered" / "README-v1.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", card, flags=re.S)
    assert len(blocks) == 3
    for block in blocks:
        code = block + "\nresult = frame if 'frame' in dir() else per_episode\nprint(len(result))\n"
        out = subprocess.run([sys.executable, "-c", code], cwd=Path(store.root) / "roll-filtered",
                             capture_output=True,
                             text=True, timeout=120, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        assert out.returncode == 0, out.stderr
        m = store.manifest("roll-filtered@v1")
        want = m.rows if "per_episode" not in block else m.episodes
        assert int(out.stdout.split()[-1]) == want


def test_the_card_command_writes_it_again(store, tmp_path):
    from ..conftest import run_cli as cli

    card = Path(store.root) / "roll" / "README-v1.md"
    card.unlink()
    r = cli("datasets", "card", "roll@v1", "--store", str(Path(store.root)), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["card"] == str(card) and card.is_file()


def test_a_card_that_cannot_be_written_does_not_undo_the_publish(tmp_path, monkeypatch, capsys):
    from safelane.datasets import cards as cards_module
    from safelane.datasets.errors import StoreError
    from safelane.datasets.validate import validate

    def broken(*args, **kwargs):
        raise StoreError("the card broke")

    monkeypatch.setattr(cards_module, "card_markdown", broken)   # where the store calls it
    store = DatasetStore(tmp_path)
    v = collect(CollectConfig("roll", episodes=2, policy="rule", num_envs=2), store, progress=False)
    assert v == "roll@v1" and validate(store, v) == []
    assert "warning: roll@v1 is published but its dataset card was not written (the card broke)" \
        in capsys.readouterr().err
    assert not (tmp_path / "roll" / "README-v1.md").exists()
    monkeypatch.undo()
    store.write_card(v)
    assert (tmp_path / "roll" / "README-v1.md").is_file()
