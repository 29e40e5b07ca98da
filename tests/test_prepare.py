"""``lerobot-layerroute-prepare`` on stand-ins of the published v2.0/v2.1 datasets (issue 20).

The stand-ins (:mod:`lerobot_layerroute.fixtures.published`) are written file by file in the
published formats: GR00T's GR1 (float64 44-D, ``ego_view`` h264, the prompt in
``annotation.human.coarse_action``, ``tasks.jsonl`` index 0 empty, no ``frame_index``), Bridge (four
AV1 cameras, 5 fps) and Fractal (256x320 at 3 fps). Prepared outputs are loaded with
``LeRobotDataset(root=...)`` offline.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lerobot_layerroute.fixtures.commands import subprocess_env
from lerobot_layerroute.fixtures.published import (
    GR1_DEFAULT_TASK,
    GR1_TASK_COLUMN,
    build_bridge_v20,
    build_fractal_v20,
    build_gr1_v20,
)
from lerobot_layerroute.prepare import PrepareConfig, PrepareError, prepare_dataset
from lerobot_layerroute.prepare.cli import main as prepare_main
from lerobot_layerroute.prepare.quantiles import REQUIRED_STATS

REPO = Path(__file__).resolve().parents[1]
BRIDGE_IMAGE_0 = "observation.images.image_0"
GR1_PROMPTS = (GR1_DEFAULT_TASK, "unlocked_waist: pick the apple from the counter and place it in the bowl")


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The three v2.0 stand-ins, built once (read-only for the tests: copy before changing one)."""
    root = tmp_path_factory.mktemp("published")
    return {
        "gr1": build_gr1_v20(root / "gr1", task=GR1_PROMPTS, episodes=2, frames=10),
        "bridge": build_bridge_v20(root / "bridge", episodes=2, frames=10),
        "fractal": build_fractal_v20(root / "fractal", episodes=3, frames=8),
    }


def _prepare(source: Path, target: Path, **flags) -> object:
    return prepare_dataset(PrepareConfig(input_dir=str(source), output_dir=str(target), **flags))


def _load(root: Path):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root)


def _copy(source: Path, tmp_path: Path, name: str) -> Path:
    return Path(shutil.copytree(source, tmp_path / name))


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _assert_quantiles(stats: dict, key: str, dim: int) -> None:
    for name in REQUIRED_STATS:
        assert name in stats[key], f"{key} has no {name}"
    assert np.asarray(stats[key]["q01"]).shape == (dim,)
    order = [np.asarray(stats[key][s]) for s in ("min", "q01", "q10", "q50", "q90", "q99", "max")]
    for low, high in itertools.pairwise(order):
        assert np.all(low <= high + 1e-6)


def test_gr1_float32_quantiles_prompt_from_annotation(sources, tmp_path):
    import torch

    summary = _prepare(sources["gr1"], tmp_path / "gr1")
    ds = _load(tmp_path / "gr1")
    assert ds.meta.info.codebase_version == "v3.0"
    for key in ("observation.state", "action", "timestamp", "next.reward"):
        assert ds.meta.features[key]["dtype"] == "float32"
    assert ds.meta.camera_keys == ["observation.images.ego_view"]
    _assert_quantiles(ds.meta.stats, "observation.state", 44)
    _assert_quantiles(ds.meta.stats, "action", 44)
    # the data are the source's values, as float32; frame_index rebuilt from the position
    source = pq.read_table(sources["gr1"] / "data/chunk-000/episode_000001.parquet")
    item = ds[10 + 3]
    assert item["observation.state"].dtype == torch.float32
    np.testing.assert_allclose(
        item["observation.state"].numpy(), np.asarray(source["observation.state"][3].as_py()), rtol=1e-6
    )
    assert int(item["frame_index"]) == 3 and int(item["episode_index"]) == 1
    assert item["observation.images.ego_view"].shape == (3, 256, 256)
    # every frame's task is its annotation's prompt (task_index is 0 = "" in the source)
    assert item["task"] == GR1_PROMPTS[1] and ds[0]["task"] == GR1_PROMPTS[0]
    tasks = ds.meta.tasks
    texts = [tasks.index[tasks["task_index"] == int(i)][0] for i in ds.hf_dataset["task_index"]]
    assert all(t.strip() for t in texts)
    assert set(texts) == set(GR1_PROMPTS)
    assert summary.tasks == 2 and "frame_index" in summary.rebuilt_columns
    assert {"observation.state", "action", "timestamp"} <= set(summary.cast_to_float32)


def test_bridge_keeps_only_image_0(sources, tmp_path):
    target = tmp_path / "bridge"
    summary = _prepare(sources["bridge"], target, cameras=BRIDGE_IMAGE_0)
    ds = _load(target)
    assert ds.meta.camera_keys == [BRIDGE_IMAGE_0]
    assert [p.name for p in (target / "videos").iterdir()] == [BRIDGE_IMAGE_0]
    item = ds[5]
    assert [k for k in item if k.startswith("observation.images.")] == [BRIDGE_IMAGE_0]
    assert item[BRIDGE_IMAGE_0].shape == (3, 256, 256)
    assert ds.meta.fps == 5 and ds.meta.features["observation.state"]["dtype"] == "float32"
    _assert_quantiles(ds.meta.stats, "action", 7)
    assert set(ds.meta.stats) >= {BRIDGE_IMAGE_0} and "observation.images.image_1" not in ds.meta.stats
    assert len(summary.dropped_cameras) == 3
    assert "q01" in ds.meta.stats[BRIDGE_IMAGE_0] and np.asarray(
        ds.meta.stats[BRIDGE_IMAGE_0]["mean"]
    ).shape == (3, 1, 1)


def test_fractal_256x320_at_3_fps(sources, tmp_path):
    _prepare(sources["fractal"], tmp_path / "fractal")
    ds = _load(tmp_path / "fractal")
    assert ds.meta.fps == 3 and ds.num_episodes == 3 and ds.num_frames == 24
    assert ds[23]["observation.images.image"].shape == (3, 256, 320)
    _assert_quantiles(ds.meta.stats, "observation.state", 8)
    assert all(ds[i]["task"] for i in (0, 8, 16))


def test_second_run_gives_the_same_folder(sources, tmp_path):
    target = tmp_path / "out"
    _prepare(sources["fractal"], target)
    first = _hashes(target)
    assert any(k.endswith(".parquet") for k in first) and "meta/stats.json" in first
    # the same source and flags again: left as it is
    again = _prepare(sources["fractal"], target)
    assert again.up_to_date and _hashes(target) == first
    # --overwrite rebuilds it from scratch: byte for byte the same files
    (target / "meta" / "stats.json").write_text("{}")
    _prepare(sources["fractal"], target, overwrite=True)
    assert _hashes(target) == first
    # other flags into a prepared folder, or any other non-empty folder: refused, untouched
    with pytest.raises(PrepareError, match=r"not empty.*--overwrite=true"):
        _prepare(sources["fractal"], target, skip_broken=True)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(PrepareError, match="not a folder this command prepared"):
        _prepare(sources["fractal"], other)
    assert (other / "notes.txt").read_text() == "keep me"


def test_v21_input(tmp_path):
    source = build_fractal_v20(tmp_path / "fractal_v21", episodes=2, frames=6, codebase_version="v2.1")
    assert (source / "meta/episodes_stats.jsonl").is_file()
    summary = _prepare(source, tmp_path / "out")
    assert summary.source_version == "v2.1"
    ds = _load(tmp_path / "out")
    assert ds.num_frames == 12
    _assert_quantiles(ds.meta.stats, "action", 7)


def test_other_versions_and_layouts_are_one_clear_error(sources, tmp_path):
    source = _copy(sources["fractal"], tmp_path, "old")
    info_path = source / "meta/info.json"
    info = json.loads(info_path.read_text())
    for version, expected in (
        ("v1.6", "codebase_version 'v1.6'.*reads v2.0 and v2.1"),
        ("v3.0", "LeRobot v3.0 already"),
    ):
        info_path.write_text(json.dumps({**info, "codebase_version": version}))
        with pytest.raises(PrepareError, match=expected):
            _prepare(source, tmp_path / "out")
    info_path.unlink()
    with pytest.raises(PrepareError, match=r"no meta/info.json; it holds data/, meta/, videos/"):
        _prepare(source, tmp_path / "out")
    with pytest.raises(PrepareError, match=r"'wrist' matches no camera.*observation\.images\.image"):
        _prepare(sources["fractal"], tmp_path / "out", cameras="wrist")
    assert not (tmp_path / "out").exists()


def test_missing_and_unreadable_files_named_and_skipped(sources, tmp_path):
    source = _copy(sources["fractal"], tmp_path, "broken")
    (source / "data/chunk-000/episode_000001.parquet").unlink()
    video = source / "videos/chunk-000/observation.images.image/episode_000002.mp4"
    video.write_bytes(video.read_bytes()[:200])
    with pytest.raises(PrepareError) as error:
        _prepare(source, tmp_path / "out")
    message = str(error.value)
    assert "data/chunk-000/episode_000001.parquet: missing" in message
    assert "observation.images.image/episode_000002.mp4: unreadable" in message
    assert "--skip_broken=true" in message
    summary = _prepare(source, tmp_path / "out", skip_broken=True)
    assert summary.episodes == 1 and len(summary.skipped) == 2
    ds = _load(tmp_path / "out")
    assert ds.num_episodes == 1 and ds.num_frames == 8
    assert ds[7]["observation.images.image"].shape == (3, 256, 320)


def test_truncated_parquet_is_named(sources, tmp_path):
    source = _copy(sources["bridge"], tmp_path, "truncated")
    data = source / "data/chunk-000/episode_000000.parquet"
    data.write_bytes(data.read_bytes()[:-40])
    with pytest.raises(PrepareError, match=r"episode 0: data/chunk-000/episode_000000.parquet: unreadable"):
        _prepare(source, tmp_path / "out", cameras="image_0")


def test_empty_task_names_the_episode(sources, tmp_path):
    source = _copy(sources["gr1"], tmp_path, "empty_task")
    path = source / "data/chunk-000/episode_000001.parquet"
    table = pq.read_table(path)
    column = table.schema.get_field_index(GR1_TASK_COLUMN)
    ids = np.array(table[GR1_TASK_COLUMN].to_numpy())
    ids[4:] = 0  # tasks.jsonl index 0 is ""
    pq.write_table(table.set_column(column, GR1_TASK_COLUMN, pa.array(ids)), path)
    with pytest.raises(
        PrepareError, match=r"episode 1 \(data/chunk-000/episode_000001.parquet\): 6 of 10 frames"
    ):
        _prepare(source, tmp_path / "out")
    # reading GR00T's task_index (0 = "" everywhere) is the same error, with a pointer to the annotation
    with pytest.raises(PrepareError, match=r"episode 0 .*empty task.*--task_from=COLUMN"):
        _prepare(sources["gr1"], tmp_path / "out", task_from="task_index")


def test_cli_entry_point_and_module(sources, tmp_path, capsys):
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["lerobot-layerroute-prepare"] == "lerobot_layerroute.prepare.cli:main"
    target = tmp_path / "cli"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "lerobot_layerroute.prepare",
            f"--input_dir={sources['bridge']}",
            f"--output_dir={target}",
            "--cameras=image_0",
        ],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "episodes: 2, frames: 20" in result.stdout
    assert f"cameras: {BRIDGE_IMAGE_0} 256x256" in result.stdout
    assert "tasks: 2" in result.stdout
    assert (target / "meta/info.json").is_file()
    # an error is one line naming the problem, exit status 2
    assert prepare_main([f"--input_dir={tmp_path / 'nowhere'}", f"--output_dir={tmp_path / 'x'}"]) == 2
    assert "is not a folder" in capsys.readouterr().err
