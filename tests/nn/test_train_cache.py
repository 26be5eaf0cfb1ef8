"""The crop cache: the same samples as cutting the crops from the images, reused, rebuilt when stale."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from cslpose_cli.config import AugmentConfig, CropConfig, DataConfig
from cslpose_cli.nn import data as D
from cslpose_cli.nn.cache import CropCache, open_or_build
from conftest import REPO

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from _train_tiny import make_tiny_dataset

    return make_tiny_dataset(tmp_path_factory.mktemp("cache") / "ds", n_images=5)


def _dataset(root, method="csl", variants=3, **crop):
    data = DataConfig(dataset=str(root), workers=0, crop_variants=variants, crops_per_instance=2)
    insts = D.index_instances(data, method)
    specs = D.object_symmetries(data, insts)
    return D.CropDataset(insts, sorted(specs), specs, method, data, CropConfig(input_size=32, box="visib", **crop),
                         AugmentConfig(), seed=4)


@pytest.mark.parametrize("method", ["csl", "imos"])
def test_cached_samples_equal_the_uncached_ones(tiny, tmp_path, method):
    plain = _dataset(tiny, method)
    cached = _dataset(tiny, method)
    cached.cache = open_or_build(cached, str(tiny), "train_synth", tmp_path / "c")
    positions = list(range(3 * len(plain)))  # three epochs: every variant of every instance, fresh augmentation
    a, b = plain.batch(positions), cached.batch(positions)
    assert set(a) == set(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # Variants differ from each other, and the d-th draw of an instance takes variant d mod V.
    idx, d0 = plain.draw_at(0)
    assert plain.variant_geometry(idx, 0)[1] != plain.variant_geometry(idx, 1)[1]
    later = next(p for p in positions[1:] if plain.draw_at(p)[0] == idx and plain.draw_at(p)[1] == d0 + 3)
    assert np.array_equal(plain._raw(idx, d0, None)["image"], plain._raw(idx, d0 + 3, None)["image"])
    assert not torch.equal(plain[0]["image"], plain[later]["image"])  # same crop, fresh augmentation


def test_cache_is_reused_and_rebuilt_when_its_inputs_change(tiny, tmp_path):
    root = tmp_path / "c"
    ds = _dataset(tiny)
    built = [0]

    def progress(done, total):
        built[0] = total

    first = open_or_build(ds, str(tiny), "train_synth", root, progress)
    assert built[0] == len(ds.instances) and first.rows == 3 * len(ds.instances)
    meta = json.loads((first.folder / "meta.json").read_text())
    assert meta["schema"] == "cslpose.crop-cache/1" and meta["variants"] == 3
    built[0] = 0
    again = open_or_build(_dataset(tiny), str(tiny), "train_synth", root, progress)
    assert again.folder == first.folder and built[0] == 0  # reused, nothing cut
    other = open_or_build(_dataset(tiny, shift_std=0.2), str(tiny), "train_synth", root)
    assert other.folder != first.folder  # other crop settings: another cache
    # Re-encoding a map (new mtime) makes the old cache stale.
    inst = ds.instances[0]
    st = os.stat(inst.map_path)
    os.utime(inst.map_path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert open_or_build(_dataset(tiny), str(tiny), "train_synth", root).folder != first.folder
    # Symmetries from a models_info file (data.models_info): editing it makes the cache stale.
    info = tmp_path / "models_info.json"
    info.write_text("{}")  # only its size and time enter the key
    with_info = open_or_build(_dataset(tiny), str(tiny), "train_synth", root, models_info=str(info))
    st = os.stat(info)
    os.utime(info, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert open_or_build(_dataset(tiny), str(tiny), "train_synth", root, models_info=str(info)).folder != with_info.folder


def test_a_killed_build_leaves_nothing_that_looks_finished(tiny, tmp_path):
    root = tmp_path / "c"
    ds = _dataset(tiny)

    def kill(done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        open_or_build(ds, str(tiny), "train_synth", root, kill)
    assert not list(root.glob("*/meta.json"))
    cache = open_or_build(ds, str(tiny), "train_synth", root)  # the next run builds it afresh
    assert not list(root.glob("*.tmp-*")) and cache.rows == 3 * len(ds.instances)
    # A damaged cache is a one-line error naming the file, not a crash.
    (cache.folder / "mask.npy").write_bytes(b"garbage")
    from cslpose_cli.errors import FormatError

    with pytest.raises(FormatError, match="mask.npy"):
        CropCache(cache.folder)


def test_training_from_the_cache_gives_the_weights_of_training_without_it(tiny, tmp_path):
    from cslpose_cli.config import load_train_config
    from cslpose_cli.nn.train import train

    base = [f"data.dataset={tiny}", "train.unit=steps", "train.pretrain=2", "train.finetune=2", "train.batch_size=3",
            "train.threads=1", "data.workers=0", "data.crop_variants=2", "val.every=0", "data.objects=[1]",
            "data.min_visib_fract=0.0", "crop.input_size=32"]
    cfgs = "configs/cpu.yaml"
    preset = REPO / cfgs
    a = train(load_train_config(preset, [*base, f"out={tmp_path / 'a'}", "data.cache=false"]))[0]
    b = train(load_train_config(preset, [*base, f"out={tmp_path / 'b'}", "data.cache=true",
                                         f"data.cache_dir={tmp_path / 'cache'}"]))[0]
    assert list((tmp_path / "cache").glob("train_synth-*/meta.json"))
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
