"""The seed table: one row per run's results, the mean and the sample SD over runs."""

from __future__ import annotations

import dataclasses
import json
import statistics

import pytest

from bev_connector.eval.metrics import EvalRecord, evaluate_records, paired_bootstrap
from bev_connector.experiments.seeds import format_seed_table, main, seed_row

STRATA = ("ego_visible", "helper_only")


def _records(wrong_every: int) -> list[EvalRecord]:
    """Blockage and LoS questions over 4 episodes, half of them helper-only; one answer in `wrong_every` wrong."""
    records = []
    for index in range(64):
        task = ("los", "blockage")[index % 2]
        label = (index // 2) % 2
        wrong = index % wrong_every == 0
        prediction = 1 - label if wrong else label
        records.append(EvalRecord(f"{index % 4}/{index}/{task}/0", index % 4, task, "noon", label, prediction,
                                  score=prediction - 0.5, stratum=STRATA[(index // 4) % 2]))  # fmt: skip
    return records


def _run(seed: int, bev_every: int, ego_every: int) -> dict:
    bev, ego = _records(bev_every), _records(ego_every)
    dropped = [dataclasses.replace(r, prediction=0) for r in bev]
    systems = {name: {"evaluations": {"likelihood": evaluate_records(records, num_resamples=20)}}
               for name, records in (("bev_injection", bev), ("ego_llm_img_lidar", ego),
                                     ("bev_injection_helpers_dropped", dropped))}  # fmt: skip
    paired = {}
    for other, records in (("ego_llm_img_lidar", ego), ("bev_injection_helpers_dropped", dropped)):
        helper_only = [[r for r in rs if r.stratum == "helper_only"] for rs in (bev, records)]
        paired[f"bev_injection - {other}"] = {
            **paired_bootstrap(bev, records, num_resamples=20),
            "by_stratum": {"helper_only": paired_bootstrap(*helper_only, num_resamples=20)},
        }
    return {"seeds": {"training": seed, "encoder": 0}, "systems": systems, "paired": paired}


def test_each_run_is_a_row_and_the_last_row_is_the_mean_and_sd_over_runs(tmp_path, capsys):
    runs = [_run(1, 3, 5), _run(0, 4, 2)]
    rows = [seed_row(run) for run in runs]
    values = [float(row["bev_injection"]) for row in rows]
    assert values[0] == runs[0]["systems"]["bev_injection"]["evaluations"]["likelihood"]["by_stratum"][
        "helper_only"]["blockage"]["balanced_accuracy"]  # fmt: skip
    lines = format_seed_table(runs).splitlines()
    assert len(lines) == 2 + 2 + 1
    assert lines[2].startswith("| 0 | 0 |") and lines[3].startswith("| 1 | 0 |")  # sorted by seed
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    summary = [cell.strip() for cell in lines[-1].strip("|").split("|")]
    assert summary[0] == "mean ± SD (2 runs)"
    column = header.index("BEV injection, blockage bal-acc (helper_only)")
    assert summary[column] == f"{100 * statistics.mean(values):.1f} ± {100 * statistics.stdev(values):.1f}"
    difference = [float(row["bev_injection - ego_llm_img_lidar"]["difference"]) for row in rows]
    column = header.index("BEV injection - ego LLM Img+LiDAR [95% CI]")
    assert summary[column] == f"{100 * statistics.mean(difference):+.1f} ± {100 * statistics.stdev(difference):.1f}"
    aucs = [r["systems"]["bev_injection"]["evaluations"]["likelihood"]["by_stratum"]["helper_only"]["blockage"]["auc"]
            for r in sorted(runs, key=lambda r: r["seeds"]["training"])]  # fmt: skip
    assert min(aucs) < max(aucs)  # the two runs differ, so the SD is not 0
    assert summary[header.index("BEV injection, blockage AUC (helper_only)")] == (
        f"{100 * statistics.mean(aucs):.1f} ± {100 * statistics.stdev(aucs):.1f}"
    )
    # no readout decoding in these runs, and a run without the helpers-dropped system: those cells stay empty
    assert summary[header.index("BEV injection readout, blockage bal-acc (helper_only)")] == "-"
    del runs[0]["systems"]["bev_injection_helpers_dropped"], runs[0]["paired"]["bev_injection - bev_injection_helpers_dropped"]
    row = [cell.strip() for cell in format_seed_table(runs).splitlines()[3].strip("|").split("|")]
    assert row[header.index("BEV injection, helpers dropped, blockage bal-acc (helper_only)")] == "-"
    assert row[header.index("BEV injection - BEV injection, helpers dropped [95% CI]")] == "-"
    paths = []
    for index, run in enumerate(runs):
        paths.append(tmp_path / f"seed{index}.json")
        paths[-1].write_text(json.dumps(run))
    assert main([str(p) for p in paths]) == 0
    assert "mean ± SD (2 runs)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing.json")])
    assert "is not a file" in capsys.readouterr().err


def test_runs_of_different_recipes_get_their_own_blocks_and_are_never_averaged_together():
    command = ("python recipes/train.py --dataset_dir D --cache_name camera+lidar{enc} --output_dir O{seed} --seed {seed} "
               "--alignment_steps 1600{extra}")  # fmt: skip
    runs = []
    variants = ((0, 3, "", ""), (1, 4, "", "-encoder-seed1"), (0, 2, " --readout_from_answers True", ""))
    for seed, every, extra, enc in variants:
        run = _run(seed, every, 5)
        run["commands"] = {"train": {"bev_injection": command.format(seed=seed, extra=extra, enc=enc)}}
        runs.append(run)
    lines = format_seed_table(runs).splitlines()
    # the encoder seed in the cache's name and the seed do not split a recipe; readout_from_answers does
    assert [line.split("|")[1].strip() for line in lines[2:]] == [
        "**(no flags of its own)**", "0", "1", "mean ± SD (2 runs)", "**readout_from_answers=True**", "0", "mean ± SD (1 runs)",
    ]  # fmt: skip
    values = [seed_row(run)["bev_injection"] for run in runs[:2]]
    column = [cell.strip() for cell in lines[0].strip("|").split("|")].index(
        "BEV injection, blockage bal-acc (helper_only)"
    )
    assert lines[5].split("|")[1 + column].strip() == (
        f"{100 * statistics.mean(values):.1f} ± {100 * statistics.stdev(values):.1f}"
    )
    # one recipe: no heading row
    assert len(format_seed_table(runs[:2]).splitlines()) == 2 + 2 + 1
