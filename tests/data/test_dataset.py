import json

import numpy as np
import pytest
import scipy.io

from napas_gpt.data.dataset import load_dataset, paper_split, save_dataset
from napas_gpt.errors import NapasError


def _arrays(ds):
    return {
        "w": ds.w,
        "fz": ds.fz,
        "fz_ff": ds.fz_ff,
        "experiment": ds.experiment,
        "meta": json.dumps({"source": "test"}),
    }


def test_npz_roundtrip(tmp_path, small_dataset):
    p = save_dataset(small_dataset, tmp_path / "g.npz")
    ds = load_dataset(p)
    assert np.array_equal(ds.w, small_dataset.w) and np.array_equal(ds.y, small_dataset.y)
    assert ds.meta["source"] == small_dataset.meta["source"]
    assert ds.sha256() == small_dataset.sha256()


def test_mat_file_with_same_names_loads(tmp_path, small_dataset):
    # As a MATLAB user would save it: column vectors, a char meta
    a = _arrays(small_dataset)
    mat = {
        "w": a["w"],
        "fz": a["fz"][:, None],
        "fz_ff": a["fz_ff"][:, None],
        "experiment": a["experiment"][:, None].astype(float),
        "meta": a["meta"],
    }
    scipy.io.savemat(tmp_path / "g.mat", mat)
    ds = load_dataset(tmp_path / "g.mat")
    assert np.allclose(ds.y, small_dataset.y) and ds.meta == {"source": "test"}
    assert ds.experiment.dtype.kind == "i"


def _write(tmp_path, **over):
    base = {
        "w": np.column_stack(
            [
                np.linspace(0.01, 0.1, 10),
                np.linspace(0.02, 0.09, 10),
                np.random.default_rng(0).normal(0, 1e-6, (10, 6)),
            ]
        ),
        "fz": 92.0 + np.random.default_rng(1).normal(0, 1, 10),
        "fz_ff": np.full(10, 92.2),
        "experiment": np.repeat([0, 1], 5),
        "meta": "{}",
    }
    base.update(over)
    base = {k: v for k, v in base.items() if v is not None}
    p = tmp_path / "bad.npz"
    np.savez(p, **base)
    return p


@pytest.mark.parametrize(
    "over, match",
    [
        ({"fz": np.r_[np.nan, np.ones(9)]}, "'fz' has NaN values in 1 row"),
        ({"fz_ff": np.r_[np.inf, np.ones(9)]}, "'fz_ff' has Inf"),
        ({"w": np.ones((10, 7))}, r"'w' must have shape \(N, 8\)"),
        ({"fz": np.ones(9)}, "'fz' must have shape"),
        ({"fz": None}, "missing key"),
        ({"meta": "{not json"}, "'meta' is not valid JSON"),
    ],
)
def test_bad_files_give_one_line_errors(tmp_path, over, match):
    with pytest.raises(NapasError, match=match) as err:
        load_dataset(_write(tmp_path, **over))
    assert "\n" not in str(err.value) and str(tmp_path) in str(err.value)


def test_mm_positions_are_detected(tmp_path):
    w = np.column_stack(
        [
            np.linspace(10, 100, 10),
            np.linspace(20, 90, 10),
            np.zeros((10, 6)) + np.arange(10)[:, None] * 1e-7,
        ]
    )
    with pytest.raises(NapasError, match="looks like mm"):
        load_dataset(_write(tmp_path, w=w))


def test_duplicated_inputs_are_detected(tmp_path):
    w = np.column_stack(
        [np.linspace(0.01, 0.1, 10), np.linspace(0.02, 0.09, 10), np.zeros((10, 6))]
    )
    w[7] = w[2]
    with pytest.raises(NapasError, match="duplicated input row.*first at row 2"):
        load_dataset(_write(tmp_path, w=w))


def test_constant_target_is_detected(tmp_path):
    with pytest.raises(NapasError, match="constant"):
        load_dataset(_write(tmp_path, fz=np.full(10, 92.0)))


def test_pickled_npz_is_refused(tmp_path):
    p = tmp_path / "evil.npz"
    np.savez(p, w=np.array([object()], dtype=object))
    with pytest.raises(NapasError, match="pickled"):
        load_dataset(p)


def test_a_text_file_or_a_folder_named_npz_says_what_it_is(tmp_path):
    """Not 'pickled objects' (numpy's fallback for a non-zip file) nor 'unsupported type'."""
    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(NapasError, match=r"text.npz: not an .npz file \(no zip archive"):
        load_dataset(text)
    folder = tmp_path / "folder.npz"
    folder.mkdir()
    with pytest.raises(NapasError, match=r"folder.npz: is a folder, not a .npz or .mat file"):
        load_dataset(folder)


def test_paper_split(small_dataset):
    sp = paper_split(small_dataset, n_train=500, seed=0)
    assert len(sp.train) == 500 and sp.val_experiment == 2
    assert set(small_dataset.experiment[sp.train]) == {0, 1}
    assert np.all(small_dataset.experiment[sp.val] == 2)
    assert np.array_equal(sp.train, paper_split(small_dataset, n_train=500, seed=0).train)


def test_empty_split_errors(small_dataset):
    with pytest.raises(NapasError, match="val_experiment=9"):
        paper_split(small_dataset, val_experiment=9)
    one = small_dataset.subset(small_dataset.experiment == 0)
    with pytest.raises(NapasError, match="need >= 2 repetitions"):
        paper_split(one)
    with pytest.raises(NapasError, match="n_train must be > 0"):
        paper_split(small_dataset, n_train=0)
    # One point in the validation repetition: named, not 'BFR: validation target is constant'.
    keep = (small_dataset.experiment != 2) | (np.cumsum(small_dataset.experiment == 2) == 1)
    tiny = small_dataset.subset(keep)
    with pytest.raises(
        NapasError, match=r"validation repetition 2: 1 point\(s\)\); each needs >= 10"
    ):
        paper_split(tiny)
