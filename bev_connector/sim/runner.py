"""Generate a dataset: episodes in parallel processes, sharded over machines, resumable, then assembled.

- Parallel: `workers` spawned processes (never forked: Dr.Jit's threads do not survive a fork), each running
  whole episodes; Dr.Jit's thread pool is sized so the workers do not oversubscribe the cores.
- Sharded: `shard=(i, n)` takes the i-th of n contiguous ranges of episode indices; every shard writes into the
  same output folder (a shared file system) or into folders that are merged later (`episodes_parts/` copied
  together); the last run that finds every episode complete assembles the dataset.
- Resumable: every finished episode is renamed into place atomically (`writer.write_episode`); a rerun skips
  the finished ones and deletes half-written temporaries. The config's fingerprint is stored next to the parts,
  so episodes of another config are never mixed in.
"""

from __future__ import annotations

import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from ..atomic_write import atomic_write_json, read_json
from .config import SimulationConfig
from .writer import PARTS_DIR, completed_episodes, remove_partial_episodes

MANIFEST = "config.json"


def parse_shard(text: str) -> tuple[int, int]:
    """`"i/n"` -> `(i, n)` with `0 <= i < n`."""
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"shard must look like 'i/n' (e.g. 0/4), got {text!r}") from None
    if not 0 <= index < count:
        raise ValueError(f"shard 'i/n' needs 0 <= i < n, got {text!r}")
    return index, count


def shard_episodes(num_episodes: int, shard: tuple[int, int]) -> list[int]:
    """The contiguous range of episode indices of shard `(i, n)`."""
    index, count = shard
    return list(range(index * num_episodes // count, (index + 1) * num_episodes // count))


def check_output_folder(out_dir: str | os.PathLike) -> Path:
    """Create `out_dir` if needed and make sure we can write there (a clear error otherwise)."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as error:
        raise ValueError(f"output folder {str(out)!r} is not writable: {error.strerror or error}") from None
    return out


def _check_manifest(out: Path, config: SimulationConfig, overwrite: bool) -> None:
    parts = out / PARTS_DIR
    parts.mkdir(exist_ok=True)
    manifest = parts / MANIFEST
    fingerprint = config.fingerprint()
    if manifest.is_file():
        existing = read_json(manifest, "the fingerprint of the episodes being simulated")
        if existing["fingerprint"] != fingerprint:
            if not overwrite:
                raise ValueError(
                    f"{out} holds episodes of another configuration (fingerprint {existing['fingerprint']}, "
                    f"this one {fingerprint}); use another output folder or overwrite=True (--overwrite)"
                )
            import shutil

            shutil.rmtree(parts)
            parts.mkdir()
    if not manifest.is_file():
        atomic_write_json(manifest, {"fingerprint": fingerprint, "config": config.to_dict()}, indent=2)


def _worker_init(threads: int) -> None:
    import drjit as dr

    dr.set_thread_count(threads)


def _run_one(config: SimulationConfig, episode_index: int, out_dir: str) -> dict[str, Any]:
    """Simulate and write one episode (in a worker process); returns its light statistics."""
    from .episode import simulate_episode
    from .writer import write_episode

    result = simulate_episode(config, episode_index)
    start, cpu = time.perf_counter(), time.process_time()
    write_episode(out_dir, result)
    timings = {**result.stats["timings_s"], "write": time.perf_counter() - start}
    cpu_s = {**result.stats["cpu_s"], "write": time.process_time() - cpu}
    return {"episode": episode_index, "frames": config.num_frames, "timings_s": timings, "cpu_s": cpu_s}


def finished_fingerprint(out_dir: str | os.PathLike) -> str | None:
    """The fingerprint of the finished dataset in `out_dir` (its `simulation.json`), None when there is none."""
    path = Path(out_dir) / "simulation.json"
    if not path.is_file():
        return None
    record = read_json(path, "the dataset's simulation record")
    return str(record.get("fingerprint")) if isinstance(record, dict) else None


def is_assembled(out_dir: str | os.PathLike, config: SimulationConfig) -> bool:
    """The folder holds a complete dataset of exactly this config."""
    return finished_fingerprint(out_dir) == config.fingerprint()


def check_no_other_dataset(out_dir: str | os.PathLike, config: SimulationConfig, overwrite: bool) -> None:
    """Refuse a folder that holds a finished dataset of another config, unless `overwrite`.

    The parts folder (and its fingerprint) is gone once a dataset is assembled, so `simulation.json` is what
    tells a finished dataset's config.
    """
    existing = finished_fingerprint(out_dir)
    if existing is not None and existing != config.fingerprint() and not overwrite:
        raise ValueError(
            f"{out_dir} holds a finished dataset of another configuration (fingerprint {existing}, this one "
            f"{config.fingerprint()}); use another output folder, or --overwrite (overwrite=True) to replace it"
        )


def generate(
    config: SimulationConfig,
    out_dir: str | os.PathLike,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    progress: bool = True,
    assemble: bool = True,
    overwrite: bool = False,
    keep_parts: bool = False,
    parquet: bool = False,
) -> dict[str, Any]:
    """Simulate the missing episodes of this shard, then assemble the dataset when every episode is done.

    Args:
        config: the dataset configuration.
        out_dir: output folder (created; must be writable).
        workers: parallel processes (1 = in this process).
        shard: `(i, n)`: simulate only the i-th of n contiguous ranges of episodes.
        progress: tqdm progress bar.
        assemble: build the final tables when all episodes exist.
        overwrite: discard parts of another configuration found in `out_dir`.
        keep_parts: keep `episodes_parts/` after assembly.
        parquet: also export parquet files.

    Returns:
        `{"status": "assembled" | "partial" | "already complete", "summary": ..., "episodes_run": [...]}`.
    """
    from tqdm.auto import tqdm

    from .llvm import ensure_llvm

    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    shard_episodes(config.num_episodes, shard)  # validates
    out = check_output_folder(out_dir)
    if is_assembled(out, config) and not overwrite:
        summary = read_json(out / "simulation.json", "the dataset's simulation record")["summary"]
        return {"status": "already complete", "summary": summary, "episodes_run": []}
    check_no_other_dataset(out, config, overwrite)
    _check_manifest(out, config, overwrite)
    ensure_llvm()  # a clear error here, before any worker starts
    remove_partial_episodes(out)
    todo = [e for e in shard_episodes(config.num_episodes, shard) if e not in completed_episodes(out)]

    start = time.perf_counter()
    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(todo) * config.num_frames, unit="frame", desc="simulate", disable=not progress)
    if workers == 1 or len(todo) <= 1:
        for episode in todo:
            results.append(_run_one(config, episode, str(out)))
            bar.update(config.num_frames)
    else:
        import multiprocessing

        threads = max(1, (os.cpu_count() or 1) // workers)
        with ProcessPoolExecutor(
            max_workers=min(workers, len(todo)),
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init,
            initargs=(threads,),
        ) as pool:
            futures = [pool.submit(_run_one, config, episode, str(out)) for episode in todo]
            for future in as_completed(futures):
                results.append(future.result())
                bar.update(config.num_frames)
    bar.close()
    wall = time.perf_counter() - start
    run_info = {
        "wall_s": round(wall, 2),
        "frames_simulated": sum(r["frames"] for r in results),
        "workers": workers,
        "shard": list(shard),
        "episodes_run": sorted(r["episode"] for r in results),
        "stage_seconds": {
            stage: round(sum(r["timings_s"].get(stage, 0.0) for r in results), 2)
            for stage in ("traffic", "scene", "radio", "lidar", "cameras", "encode", "write")
        },
        "stage_cpu_seconds": {
            stage: round(sum(r["cpu_s"].get(stage, 0.0) for r in results), 2)
            for stage in ("traffic", "scene", "radio", "lidar", "cameras", "encode", "write")
        },
    }
    if not assemble or len(completed_episodes(out)) < config.num_episodes:
        return {
            "status": "partial",
            "summary": None,
            "episodes_run": run_info["episodes_run"],
            "run": run_info,
        }
    from .assemble import assemble_dataset

    summary = assemble_dataset(out, config, run_info, keep_parts=keep_parts, parquet=parquet)
    return {
        "status": "assembled",
        "summary": summary,
        "episodes_run": run_info["episodes_run"],
        "run": run_info,
    }
