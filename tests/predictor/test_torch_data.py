"""Window datasets for torch: fit-rnn's split, the network's own units, streamed equal to in memory."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from safelane.core.errors import ConfigError
from safelane.datasets.store import DatasetStore
from safelane.predictor.baselines import constant_velocity
from safelane.predictor.data import load_windows
from safelane.predictor.normalizer import Normalizer
from safelane.predictor.torch_data import StreamingWindowDataset, WindowDataset


def test_the_parts_are_fit_rnn_s_split_and_items_its_windows(rollout_store):
    data = load_windows(DatasetStore(rollout_store), "roll@v1", 4, 2)
    split = data.windows.split((0.8, 0.1, 0.1), seed=3)
    for name, part in zip(("train", "val", "test"), split, strict=True):
        ds = WindowDataset("roll", 4, 2, split=name, store=str(rollout_store), seed=3)
        assert len(ds) == len(part)
        want = data.windows.get(part[[0, -1]])
        for k, i in enumerate((0, -1)):
            for got, expected in zip(ds[i], want, strict=True):
                np.testing.assert_array_equal(got.numpy(), expected[k])
    assert len(WindowDataset("roll", 4, 2, store=str(rollout_store))) == len(data.windows)
    with pytest.raises(ConfigError, match="split must be one of train, val, test, all"):
        WindowDataset("roll", 4, 2, split="dev", store=str(rollout_store))
    with pytest.raises(IndexError):
        WindowDataset("roll", 4, 2, split="test", store=str(rollout_store))[10_000]


def test_normalized_items_are_the_network_s_inputs_and_targets(rollout_store):
    ds = WindowDataset("roll", 4, 2, split="val", store=str(rollout_store), normalized=True)
    raw = WindowDataset("roll", 4, 2, split="val", store=str(rollout_store))
    train = raw.windows.get(raw.windows.split()[0])
    n = Normalizer.fit(train.states, train.targets)
    np.testing.assert_allclose(ds.normalizer.state_std, n.state_std)
    s, a, t = (x.numpy() for x in raw[5])
    ns, na, nt = (x.numpy() for x in ds[5])
    np.testing.assert_allclose(ns, (s - n.state_mean) / n.state_std, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(na, a)
    want = (t - constant_velocity(s[None], 2, 1.0)[0]) / n.delta_std
    np.testing.assert_allclose(nt, want, rtol=1e-4, atol=1e-4)


def test_streamed_windows_are_the_windows_in_memory(rollout_store):
    memory = WindowDataset("roll", 4, 2, split="train", store=str(rollout_store))
    stream = StreamingWindowDataset("roll", 4, 2, split="train", store=str(rollout_store), batch_size=100,
                                    cache_mb=1)
    batches = list(DataLoader(stream, batch_size=None))
    assert len(batches) == len(stream) == -(-len(memory) // 100)
    got = torch.cat([b[2].flatten(1) for b in batches]).numpy()
    want = np.stack([memory[i][2].flatten().numpy() for i in range(len(memory))])
    assert got.shape == want.shape
    order = lambda x: x[np.lexsort(x.T[::-1])]  # noqa: E731 - the same windows, in any order
    np.testing.assert_array_equal(order(got), order(want))
    first = [b[0][0] for b in DataLoader(stream, batch_size=None)][:3]
    assert not all(torch.equal(x, b[0][0]) for x, b in zip(first, batches, strict=False))  # reshuffled
