"""collect and the datasets commands through the CLI, including the exact MCAP round trip."""

import json
from pathlib import Path

from ..conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[2]




def test_collect_inspect_and_mcap_round_trip(tmp_path):
    store = ["--store", str(tmp_path / "store")]
    r = cli("collect", "--policy", "rule", "--episodes", "6", "--dataset", "rollouts", "--num-envs", "3",
            *store)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "rollouts@v1"
    r = cli("collect", "--policy", "rule", "--episodes", "4", "--dataset", "rollouts", "--seed", "9",
            "--parent", "rollouts@v1", "--epsilon", "0.2", *store)
    assert r.stdout.strip() == "rollouts@v2", r.stderr
    listing = cli("datasets", "list", *store).stdout.splitlines()
    assert [line.split("\t")[0] for line in listing] == ["rollouts@v1", "rollouts@v2"]
    show = json.loads(cli("datasets", "show", "rollouts", "--json", *store).stdout)
    assert show["id"] == "rollouts@v2" and show["parents"] == ["rollouts@v1"] and show["episodes"] == 10
    assert "lineage: rollouts@v2 <- rollouts@v1" in cli("datasets", "show", "rollouts", *store).stdout
    assert cli("datasets", "validate", "rollouts@v2", *store).returncode == 0
    d = json.loads(cli("datasets", "diff", "rollouts@v1", "rollouts@v2", "--json", *store).stdout)
    assert d["files_shared"] == 1 and d["episodes"] == [6, 10]

    mcap = tmp_path / "drive.mcap"
    r = cli("datasets", "export-mcap", "rollouts@v1", "--out", str(mcap), *store)
    assert r.returncode == 0, r.stderr
    r = cli("datasets", "import-mcap", str(mcap), "--dataset", "copy", *store)
    assert r.returncode == 0 and r.stdout.strip() == "copy@v1", r.stderr
    original = json.loads(cli("datasets", "show", "rollouts@v1", "--json", *store).stdout)
    copy = json.loads(cli("datasets", "show", "copy", "--json", *store).stdout)
    # exact round trip: the re-encoded Parquet file is byte-identical (same content hash)
    assert [f["sha256"] for f in copy["files"]] == [f["sha256"] for f in original["files"]]
    assert copy["provenance"]["source_dataset"] == "rollouts@v1"
    two = str(tmp_path / "two.mcap")
    r = cli("datasets", "export-mcap", "rollouts@v1", "--episodes", "0,3", "--out", two, *store)
    assert r.returncode == 0 and "steps of rollouts@v1" in r.stdout


def test_validate_reports_a_corrupt_file_with_exit_1(tmp_path):
    store = ["--store", str(tmp_path)]
    assert cli("collect", "--policy", "rule", "--episodes", "3", "--dataset", "r", *store).returncode == 0
    parquet = next((tmp_path / "r" / "files").glob("*.parquet"))
    data = bytearray(parquet.read_bytes())
    data[100] ^= 0xFF
    parquet.write_bytes(bytes(data))
    r = cli("datasets", "validate", "r", *store)
    assert r.returncode == 1 and "sha256 mismatch" in r.stdout
    r = cli("datasets", "export-mcap", "r", "--out", str(tmp_path / "x.mcap"), *store)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
