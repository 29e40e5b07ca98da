"""Training's pre-flight (issues 20 and 21): every mixture source held to one standard before
anything is built, per-source ``cameras`` / ``task_from``, statistics groups merged as StarVLA
merges them, and ``--dry-run``'s per-source report of what reaches the model.

Uses the three session sources of ``tests/mixture_utils.py`` (copied where a test breaks one)
and two small extra sources written here (same shapes, different values) for a statistics group.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mixture_utils import NAMES, quantile_normalise, source_stats, train_args

from lerobot_layerroute.training.cli import main as cli_main
from lerobot_layerroute.training.cli import parse_config
from lerobot_layerroute.training.data import (
    build_mixture_dataset,
    build_mixture_metadata,
    build_sampler,
    check_dataset_available,
)
from lerobot_layerroute.training.data.stats import merge_feature_stats
from lerobot_layerroute.training.errors import DatasetCheckError, DatasetFormatError, TrainerSetupError
from lerobot_layerroute.training.exit_status import ExitStatus

pytestmark = pytest.mark.timeout(600)

PREPARE = "lerobot-layerroute-prepare --input_dir="


def _mixture(path: Path, sources: list[dict], header: str = "") -> Path:
    lines = ["name: preflight", *([header] if header else []), "sources:"]
    for src in sources:
        lines.append(f"  - repo_id: {src.pop('repo_id', 'local/' + src['name'])}")
        for key, value in src.items():
            lines.append(f"    {key}: {json.dumps(value)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _copy_source(data, name: str, dest: Path) -> Path:
    shutil.copytree(data.source_root(name), dest)
    return dest


def _no_model(monkeypatch) -> None:
    import lerobot.policies

    def no_model(*args, **kwargs):
        raise AssertionError("the model was built")

    monkeypatch.setattr(lerobot.policies, "make_policy", no_model)


def _refused_by_dry_run_and_training(args: list[str], out: Path, capsys, *expected: str) -> None:
    """``--dry-run`` exits 2 with the error in ``checks.dataset``; training exits 2 before the model
    is built (``make_policy`` patched to fail) and writes nothing; both messages name ``expected``."""
    assert cli_main([*args, "--dry-run"]) == ExitStatus.DATASET_INVALID
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["checks"]["dataset"].startswith("invalid:"), report["checks"]
    for text in expected:
        assert text in report["checks"]["dataset"] and text in captured.err, (text, captured.err)
    assert cli_main(args) == ExitStatus.DATASET_INVALID
    err = capsys.readouterr().err
    for text in expected:
        assert text in err, (text, err)
    assert not out.exists()


# ------------------------------------------------------------------ the must-show cases
def test_a_source_without_stats_json_is_refused_before_the_model_is_built(
    mixture_datasets, tiny_tokenizer_dir, tmp_path, monkeypatch, capsys
):
    data = mixture_datasets
    broken = _copy_source(data, "a", tmp_path / "a_nostats")
    (broken / "meta" / "stats.json").unlink()
    mixture = _mixture(
        tmp_path / "m.yaml",
        [{"name": "nostats", "root": str(broken)}, {"name": "b", "root": "b", "repo_id": "local/mixture_b"}],
    )
    _no_model(monkeypatch)
    out = tmp_path / "out"
    args = train_args(data, tiny_tokenizer_dir, out, mixture=mixture)
    _refused_by_dry_run_and_training(
        args, out, capsys, "'nostats'", str(broken / "meta" / "stats.json"), "un-normalised", PREPARE
    )


def test_a_source_with_a_truncated_parquet_file_is_refused_before_the_model_is_built(
    mixture_datasets, tiny_tokenizer_dir, tmp_path, monkeypatch, capsys
):
    data = mixture_datasets
    broken = _copy_source(data, "b", tmp_path / "b_truncated")
    parquet = sorted((broken / "data").rglob("*.parquet"))[0]
    raw = parquet.read_bytes()
    parquet.write_bytes(raw[: len(raw) // 2])
    mixture = _mixture(
        tmp_path / "m.yaml",
        [
            {"name": "a", "root": "a", "repo_id": "local/mixture_a"},
            {"name": "truncated", "root": str(broken)},
        ],
    )
    _no_model(monkeypatch)
    out = tmp_path / "out"
    args = train_args(data, tiny_tokenizer_dir, out, mixture=mixture)
    _refused_by_dry_run_and_training(args, out, capsys, "'truncated'", str(parquet), "unreadable")


# ------------------------------------------------------------------ other checks
def test_a_v20_folder_names_its_version_and_the_prepare_command(
    mixture_datasets, tiny_tokenizer_dir, tmp_path
):
    old = tmp_path / "bridge_v20"
    (old / "meta").mkdir(parents=True)
    (old / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.0", "fps": 5}))
    mixture = _mixture(tmp_path / "m.yaml", [{"name": "bridge", "root": str(old)}])
    cfg = parse_config(train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "out", mixture=mixture))
    with pytest.raises(DatasetFormatError) as e:
        check_dataset_available(cfg)
    message = str(e.value)
    assert "'bridge'" in message and "v2.0" in message and f"{PREPARE}{old} " in message
    assert "HF_HUB_OFFLINE" not in message
    # One --dataset.repo_id dataset gets the same answer.
    single = [
        a for a in train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "o") if "dataset." not in a
    ]
    cfg = parse_config([*single, "--dataset.repo_id=local/bridge", f"--dataset.root={old}"])
    with pytest.raises(DatasetFormatError, match=r"v2\.0.*lerobot-layerroute-prepare"):
        check_dataset_available(cfg)


def test_one_dataset_without_statistics_is_refused_too(mixture_datasets, tiny_tokenizer_dir, tmp_path):
    broken = _copy_source(mixture_datasets, "a", tmp_path / "single")
    (broken / "meta" / "stats.json").unlink()
    single = [
        a for a in train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "o") if "dataset." not in a
    ]
    cfg = parse_config([*single, "--dataset.repo_id=local/mixture_a", f"--dataset.root={broken}"])
    with pytest.raises(DatasetCheckError, match=r"stats\.json is missing"):
        check_dataset_available(cfg)


def test_an_empty_task_is_refused_naming_the_source_and_file(mixture_datasets, tiny_tokenizer_dir, tmp_path):
    broken = _copy_source(mixture_datasets, "a", tmp_path / "a_empty_task")
    tasks = pd.read_parquet(broken / "meta" / "tasks.parquet")
    tasks.index = ["" if i == 0 else t for i, t in enumerate(tasks.index)]
    tasks.to_parquet(broken / "meta" / "tasks.parquet")
    mixture = _mixture(tmp_path / "m.yaml", [{"name": "gr1_task", "root": str(broken)}])
    cfg = parse_config(train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "out", mixture=mixture))
    with pytest.raises(DatasetCheckError) as e:
        check_dataset_available(cfg)
    assert "'gr1_task'" in str(e.value) and "empty" in str(e.value) and "task_from" in str(e.value)


# ------------------------------------------------------------------ cameras and task_from
def test_cameras_keep_list_drops_the_others_before_renaming(tmp_path, tiny_tokenizer_dir, mixture_datasets):
    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset

    root = tmp_path / "two_cams"
    make_synthetic_dataset(
        root, repo_id="local/two_cams", num_episodes=2, frames_per_episode=10, cameras=("image_0", "image_1"),
        image_size=8, state_dim=8, action_dim=4, seed=3,
    )  # fmt: skip
    mixture = _mixture(
        tmp_path / "m.yaml",
        [
            {
                "name": "bridge",
                "root": str(root),
                "cameras": ["observation.images.image_0"],
                "rename_map": {"observation.images.image_0": "observation.images.primary"},
            }
        ],
    )
    cfg = parse_config(train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "out", mixture=mixture))
    dataset = build_mixture_dataset(cfg)
    assert dataset.meta.camera_keys == ["observation.images.primary"]
    source = dataset.datasets[0]
    # The dropped camera is out of the LeRobot dataset: never read from the frame table nor decoded.
    assert source.meta.camera_keys == ["observation.images.image_0"]
    assert "observation.images.image_1" not in source.hf_dataset.column_names
    item = dataset[3]
    assert "observation.images.primary" in item
    assert not any("image_1" in k or "image_0" in k for k in item)
    assert not any(k.endswith("_is_pad") and k.startswith("observation.images") for k in item)
    # A rename of a dropped camera, and an unknown camera, name the source.
    for cameras, rename, needle in (
        (["observation.images.image_0"], {"observation.images.image_1": "x"}, "keep list"),
        (["observation.images.image_9"], {}, "observation.images.image_9"),
    ):
        bad = _mixture(
            tmp_path / "bad.yaml",
            [{"name": "bridge", "root": str(root), "cameras": cameras, "rename_map": rename}],
        )
        cfg = parse_config(train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "o", mixture=bad))
        with pytest.raises(TrainerSetupError, match=needle):
            build_mixture_metadata(cfg)


def _annotated_dataset(root: Path) -> Path:
    """Two episodes whose task_index names a placeholder, with the prompt in an int64 annotation column."""
    from lerobot.datasets import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.images.ego_view": {"dtype": "image", "shape": (8, 8, 3), "names": ["h", "w", "c"]},
        "annotation.human.coarse_action": {"dtype": "int64", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/gr1", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    prompts = ["pick the bottle", "place the can in the drawer"]
    for episode in range(2):
        for _ in range(12):
            ds.add_frame(
                {
                    "observation.state": rng.normal(size=8).astype(np.float32),
                    "action": rng.normal(size=4).astype(np.float32),
                    "observation.images.ego_view": rng.integers(0, 255, (8, 8, 3), dtype=np.uint8),
                    # index of the prompt in meta/tasks: the "placeholder" is task 0
                    "annotation.human.coarse_action": np.array([1 + episode], dtype=np.int64),
                    "task": "placeholder" if episode == 0 else prompts[0],
                }
            )
        ds.save_episode()
    ds.finalize()
    # meta/tasks: 0 placeholder, 1 "pick the bottle", 2 "place the can in the drawer"
    tasks = pd.DataFrame({"task_index": [0, 1, 2]}, index=["placeholder", *prompts])
    tasks.to_parquet(root / "meta" / "tasks.parquet")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_tasks"] = 3
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def test_task_from_takes_the_frames_task_from_an_annotation_column(
    tmp_path, tiny_tokenizer_dir, mixture_datasets
):
    root = _annotated_dataset(tmp_path / "gr1")
    entry = {"name": "gr1", "root": str(root), "task_from": "annotation.human.coarse_action"}
    mixture = _mixture(tmp_path / "m.yaml", [entry])
    cfg = parse_config(train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "out", mixture=mixture))
    check_dataset_available(cfg)
    dataset = build_mixture_dataset(cfg)
    tasks = [dataset[i]["task"] for i in range(len(dataset))]
    assert tasks == ["pick the bottle"] * 12 + ["place the can in the drawer"] * 12
    assert "annotation.human.coarse_action" not in dataset.meta.features
    missing = _mixture(tmp_path / "missing.yaml", [{**entry, "task_from": "annotation.human.fine_action"}])
    cfg = parse_config(train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "o", mixture=missing))
    with pytest.raises(Exception, match=r"'gr1'.*annotation\.human\.fine_action"):
        build_mixture_metadata(cfg)


# ------------------------------------------------------------------ statistics groups
@pytest.fixture(scope="module")
def grouped(tmp_path_factory, mixture_datasets):
    """Two extra sources of one space (state 6, action 4, camera front: source a's) for a group."""
    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset

    base = tmp_path_factory.mktemp("grouped")
    for name, scale, offset, seed in (("t1", 2.0, 1.0, 21), ("t2", 0.5, -2.0, 22)):
        make_synthetic_dataset(
            base / name, repo_id=f"local/{name}", num_episodes=2, frames_per_episode=15, cameras=("front",),
            image_size=8, state_dim=6, action_dim=4, seed=seed, value_scale=scale, value_offset=offset,
        )  # fmt: skip
    return base


def _stats(root: Path) -> dict:
    raw = json.loads((root / "meta" / "stats.json").read_text())
    return {k: {s: np.asarray(v, dtype=np.float64) for s, v in d.items()} for k, d in raw.items()}


def _starvla_reference(stats: list[dict], weights: list[float], mixing: str) -> dict:
    """StarVLA's compute_overall_statistics, written from its code (normalised sampling weights)."""
    w = np.asarray(weights) / np.sum(weights)
    mean = sum(wi * s["mean"] for wi, s in zip(w, stats, strict=True))
    second = sum(wi * (s["std"] ** 2 + s["mean"] ** 2) for wi, s in zip(w, stats, strict=True))
    q01 = np.stack([s["q01"] for s in stats])
    q99 = np.stack([s["q99"] for s in stats])
    return {
        "mean": mean,
        "std": np.sqrt(second - mean**2),
        "min": np.min(np.stack([s["min"] for s in stats]), axis=0),
        "max": np.max(np.stack([s["max"] for s in stats]), axis=0),
        "q01": np.average(q01, axis=0, weights=w) if mixing == "weighted_average" else q01.min(axis=0),
        "q99": np.average(q99, axis=0, weights=w) if mixing == "weighted_average" else q99.max(axis=0),
    }


@pytest.mark.parametrize("rule", ["min_max", "weighted_average"])
def test_a_stats_group_shares_statistics_merged_as_starvla_merges_them(
    rule, grouped, mixture_datasets, tiny_tokenizer_dir, tmp_path
):
    from lerobot.policies import make_pre_post_processors

    data = mixture_datasets
    mixture = _mixture(
        tmp_path / "m.yaml",
        [
            {"name": "t1", "root": str(grouped / "t1"), "weight": 1.0, "stats_group": "gr1"},
            {"name": "a", "root": "a", "repo_id": "local/mixture_a", "weight": 2.0},
            {"name": "t2", "root": str(grouped / "t2"), "weight": 3.0, "stats_group": "gr1"},
        ],
        header=f"stats_merge: {rule}",
    )
    cfg = parse_config(train_args(data, tiny_tokenizer_dir, tmp_path / "out", mixture=mixture))
    dataset = build_mixture_dataset(cfg)
    meta = dataset.meta
    assert meta.source_names == dataset.source_names == ["gr1", "a"]
    assert meta.sampling_names == ["t1", "a", "t2"]
    member = [_stats(grouped / "t1"), _stats(grouped / "t2")]
    for key in ("observation.state", "action"):
        expected = _starvla_reference([m[key] for m in member], [1.0, 3.0], rule)
        for stat, value in expected.items():
            np.testing.assert_allclose(meta.source_stats["gr1"][key][stat], value, rtol=1e-5, atol=1e-6)
    # A group of one keeps its source's statistics exactly.
    for stat, value in source_stats(data, "a")["action"].items():
        np.testing.assert_array_equal(np.asarray(meta.source_stats["a"]["action"][stat], np.float64), value)
    # Frames of t2 are normalised with the group's statistics; source_index indexes groups.
    t2_first = int(dataset.offsets[2])
    item = dataset[t2_first]
    assert int(item["source_index"]) == 0
    state = np.asarray(
        pd.read_parquet(sorted((grouped / "t2" / "data").rglob("*.parquet"))[0])["observation.state"].iloc[0]
    )
    merged = {k: np.asarray(v, np.float64) for k, v in meta.source_stats["gr1"]["observation.state"].items()}
    np.testing.assert_allclose(
        item["observation.state"].numpy(), quantile_normalise(state, merged), atol=1e-5
    )
    assert int(dataset[int(dataset.offsets[1])]["source_index"]) == 1
    # Sampling and data/share stay per source; the checkpoint's steps key statistics by group.
    sampler = build_sampler(cfg, dataset, rank=0, world_size=1)
    assert sampler.source_names == ["t1", "a", "t2"]
    assert np.allclose(sampler.probabilities, [1 / 6, 2 / 6, 3 / 6])
    pre, post = make_pre_post_processors(policy_cfg=cfg.policy, dataset_stats={}, dataset_meta=meta)
    step = next(s for s in pre.steps if getattr(s, "source_names", None))
    unnormalizer = next(s for s in post.steps if getattr(s, "source_names", None))
    assert step.source_names == unnormalizer.source_names == ["gr1", "a"]
    np.testing.assert_allclose(
        step.source_stats("gr1")["action"]["q99"].numpy(),
        meta.source_stats["gr1"]["action"]["q99"],
        rtol=1e-6,
    )


def test_group_merge_rules_against_lerobot_aggregate_stats():
    """``frames`` is LeRobot's aggregate_stats (frame-count weights)."""
    from lerobot.datasets.compute_stats import aggregate_feature_stats

    rng = np.random.default_rng(0)
    parts = []
    for n in (30, 90):
        x = rng.normal(size=(n, 3)) * rng.uniform(0.5, 2) + rng.uniform(-1, 1)
        q = np.quantile(x, [0.01, 0.99], axis=0)
        parts.append(
            {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0), "count": np.array([n]),
             "q01": q[0], "q99": q[1]}
        )  # fmt: skip
    ours = merge_feature_stats(parts, [30, 90], "frames")
    theirs = aggregate_feature_stats(parts)
    for key, value in theirs.items():
        np.testing.assert_allclose(ours[key], value, rtol=1e-10, err_msg=key)


def test_sources_of_one_group_must_share_one_space(mixture_datasets, tiny_tokenizer_dir, tmp_path):
    mixture = _mixture(
        tmp_path / "m.yaml",
        [
            {"name": "a", "root": "a", "repo_id": "local/mixture_a", "stats_group": "g"},
            {"name": "c", "root": "c", "repo_id": "local/mixture_c", "stats_group": "g"},
        ],
    )
    cfg = parse_config(train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "out", mixture=mixture))
    with pytest.raises(Exception, match=r"'a' and 'c' share stats_group 'g'.*observation\.state"):
        build_mixture_metadata(cfg)


# ------------------------------------------------------------------ the dry run's spaces
def test_dry_run_reports_what_reaches_the_model_per_source(
    mixture_datasets, tiny_tokenizer_dir, tmp_path, capsys
):
    args = train_args(
        mixture_datasets,
        tiny_tokenizer_dir,
        tmp_path / "out",
        extra=[
            "--policy.observation_transforms=[layerroute_state_select]",
            '--policy.observation_transform_args={"layerroute_state_select": {"slices": [[0, 2], [5, 8]]}}',
        ],
    )
    assert cli_main([*args, "--dry-run"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["checks"]["dataset"] == "ok"
    sources = {s["name"]: s for s in report["mixture"]["sources"]}
    assert set(sources) == set(NAMES)
    spaces = {n: s["model_inputs"] for n, s in sources.items()}
    assert spaces["a"]["cameras"] == ["observation.images.front"]
    assert spaces["a"]["filler_cameras"] == ["observation.images.wrist"]
    assert spaces["b"]["cameras"] == ["observation.images.wrist"]
    assert spaces["a"]["state"] == {"source": [6], "model": [5]}  # padded to 8, then 2 + 3 selected
    assert spaces["b"]["state"] == {"source": [8], "model": [5]}
    assert spaces["b"]["action"]["source"] == [7] and spaces["a"]["action"]["source"] == [4]
    assert report["mixture"]["normalization"]["stats_groups"] == {n: [n] for n in NAMES}
