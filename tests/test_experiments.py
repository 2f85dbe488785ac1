"""The ablation runner: which runs a suite needs, resumable runs, mean ± std tables, the ordering verdict."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from dynflowdrive.cli import main
from dynflowdrive.compose import compose_config
from dynflowdrive.config import WorldConfig
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.errors import UserError
from dynflowdrive.experiments import main_job, reports, runs, suites
from dynflowdrive.experiments.reports import ordering_verdict, summarise
from dynflowdrive.experiments.suites import RETUNED, SUITES, Table, suite_variants

TINY_RUN = ("world_model.vae_path=", "vae.block_out_channels=[8,16]", "vae.norm_num_groups=8",
            "train.max_steps=4")


def record(l2_val: float, l2_test: float, cr_test: float = 0.1, seed: int = 0) -> dict:
    return {"seed": seed, "val": {"l2_avg": l2_val, "collision_avg": 0.0},
            "test": {"l2_avg": l2_test, "collision_avg": cr_test}}


def test_the_paper_suite_trains_each_variant_once():
    keys = suite_variants(SUITES["paper"])
    assert len(keys) == len(set(keys)) == 12
    assert keys[:5] == ["vanilla", "static_wm", "dyn_wm", "ms_only", "dynflowdrive"]
    assert {"k1", "k3", "k10", "dyn_wm_scene", "select_rec", "vanilla_lr0.00015", "vanilla_lr0.0015"} <= set(keys)
    config = suites.run_config(suites.VARIANTS["k10"], "default", seed=2)
    assert (config.world_model.num_steps, config.seed, config.model.ego_status) == (10, 2, True)
    assert config.selection.criterion == "l2_rec_stability" and config.train.max_steps == 300


def test_the_cost_suite_reuses_the_paper_runs_and_sizes_the_lean_world_model_down():
    assert suite_variants(suites.SUITES["cost"]) == ["vanilla", "dynflowdrive", "dfd_lean"]
    lean = suites.run_config(suites.VARIANTS["dfd_lean"], "default", seed=1)
    default = suites.run_config(suites.VARIANTS["dynflowdrive"], "default", seed=1)
    world = lean.world_model
    assert (world.width, world.feedforward, world.layers, world.latent_pool) == (64, 128, 1, 4)
    assert (default.world_model.width, default.world_model.layers, default.world_model.latent_pool) == (128, 2, 2)
    assert lean.selection == default.selection and lean.train == default.train and lean.model == default.model


def test_mean_and_sample_std_over_seeds_and_the_retuned_row():
    results = {"vanilla": [record(1.0, 1.0), record(1.2, 2.0, seed=1), record(1.4, 3.0, seed=2)],
               "vanilla_lr0.00015": [record(2.0, 0.1)],
               "vanilla_lr0.0015": [record(0.9, 5.0), record(0.1, 7.0, seed=1)],
               "dynflowdrive": [record(0.5, 0.5)]}
    table = Table("t", "t", (("Vanilla", "vanilla"), ("retuned", RETUNED), ("DFD", "dynflowdrive")))
    rows = summarise((table,), results)["t"]
    assert rows[0]["test_l2_avg"] == pytest.approx((2.0, 1.0))  # mean and the ddof=1 std of 1, 2, 3
    # the retuned row takes the lr with the lowest *val* L2 over the seeds all candidates have (seed 0: 0.9 < 1.0
    # < 2.0), not the one with the lowest test L2
    assert rows[1]["source"] == "vanilla_lr0.0015" and rows[1]["test_l2_avg"] == pytest.approx((6.0, 2 ** 0.5))
    assert rows[2]["test_l2_avg"] == (0.5, 0.0) and "test_pdms" not in rows[2]
    # each seed's test metrics, and the paired difference to vanilla over the seeds both rows have
    assert rows[0]["per_seed"][1] == {"seed": 1, "test_l2_avg": 2.0, "test_collision_avg": 0.1}
    assert rows[0]["mean"]["test_l2_avg"] == 2.0 and rows[0]["std"]["test_l2_avg"] == pytest.approx(1.0)
    assert "paired_vs_vanilla" not in rows[0]
    retuned = rows[1]["paired_vs_vanilla"]["test_l2_avg"]  # seeds 0 and 1: 5 - 1 and 7 - 2
    assert retuned["mean"] == pytest.approx(4.5) and retuned["seeds"] == [0, 1]
    # t(0.975, 1 dof) = 12.706: 4.5 -/+ 12.706 * 0.7071 / sqrt(2)
    assert retuned["ci95"] == pytest.approx([4.5 - 6.353, 4.5 + 6.353], abs=1e-3)
    assert rows[2]["paired_vs_vanilla"]["test_l2_avg"] == {"mean": -0.5, "ci95": None, "seeds": [0]}
    text = reports.markdown_tables((table,), {"t": rows})
    assert "| Vanilla | 2.000 ± 1.000 | 0.10 ± 0.00 | — |" in text
    assert "| 1 | -0.500 (1) | +0.00 (1) |" in text and "| 2 | +4.500 [-1.853, +10.853] (2) |" in text


def test_ordering_verdict_with_paired_intervals():
    keys = ["dynflowdrive", "ms_only", "dyn_wm", "static_wm", "vanilla"]
    vanilla = [1.5, 1.7, 1.3]  # seeds 0, 1, 2
    ordered = {k: [record(0, l2 - 0.1 * (4 - i), seed=s) for s, l2 in enumerate(vanilla)] for i, k in enumerate(keys)}
    # DynFlowDrive: -0.4, -0.3, -0.4 from vanilla seed by seed (noise of 0.2 m across seeds, a steady gain)
    ordered["dynflowdrive"] = [record(0, l2, seed=s) for s, l2 in enumerate((1.1, 1.4, 0.9))]
    # MS: +0.3, -0.3, -0.3; mean -0.1 and an interval that holds 0
    ordered["ms_only"] = [record(0, l2, seed=s) for s, l2 in enumerate((1.8, 1.4, 1.0))]
    verdict = ordering_verdict(summarise(SUITES["paper"][:1], ordered))
    assert "paper order NOT reproduced" in verdict  # MS's mean 1.40 is above Dyn-WM's 1.30
    # mean -0.3667, sd 0.0577 over 3 seeds, t(0.975, 2 dof) = 4.3027: -/+ 0.1434
    assert ("Dyn-WM + MS (DynFlowDrive) − vanilla, paired over 3 seed(s): -0.367 m, 95 % interval "
            "[-0.510, -0.223]: better than vanilla beyond seed noise") in verdict
    assert "- MS − vanilla, paired over 3 seed(s): -0.100 m" in verdict
    assert "no difference at this seed count (the interval holds 0)" in verdict
    shifted = {k: [record(0, 1.0 + 0.1 * i, seed=0), record(0, 1.2 + 0.1 * i, seed=1)] for i, k in enumerate(keys)}
    assert "paper order reproduced" in ordering_verdict(summarise(SUITES["paper"][:1], shifted))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablate") / "world"
    generate_dataset(root, dataclasses.replace(WorldConfig(), train_scenes=1, val_scenes=1, test_scenes=1,
                                               scene_seconds=4.0, cameras="front", workers=1), seed=0,
                     progress=False)
    return root


def test_a_run_is_scored_on_val_and_test_and_never_redone(world, tmp_path, monkeypatch):
    out = tmp_path / "run"
    extra = (*TINY_RUN, f"world_model.latent_cache_dir={tmp_path / 'latents'}")
    first = runs.run_one(suites.VARIANTS["dynflowdrive"], 0, "small", world, out, pdm=True, extra=extra)
    assert first["val"]["samples"] == first["test"]["samples"] == 8
    assert 0 <= first["test"]["pdms"] <= 100 and first["test"]["l2_avg"] > 0
    subscores = first["test"]["pdm_subscores"]  # NavSim's sub-scores beside the PDMS, 0-100
    assert {"nc", "dac", "ttc", "ep", "c"} <= subscores.keys() and all(0 <= v <= 100 for v in subscores.values())
    assert json.loads((out / "metrics.json").read_text()) == first
    assert list((tmp_path / "latents").glob("latents-train-*.safetensors"))  # the VAE ran once, into the file
    monkeypatch.setattr("dynflowdrive.train.loop.train", lambda *a, **k: pytest.fail("trained again"))
    assert runs.run_one(suites.VARIANTS["dynflowdrive"], 0, "small", world, out, extra=extra) == first
    # another scoring setting is not another run: the same run, its PDMS scored again (not trained) and kept
    jerk = runs.run_one(suites.VARIANTS["dynflowdrive"], 0, "small", world, out,
                               extra=(*extra, "pdm.velocity_regulariser=jerk"))
    assert jerk["test"]["pdm_scorer"].startswith("NavSim v1.1 PDM score, jerk velocity fit")
    assert jerk["test"]["l2_avg"] == first["test"]["l2_avg"] and jerk["train_seconds"] == first["train_seconds"]
    assert json.loads((out / "metrics.json").read_text()) == jerk
    monkeypatch.setattr(runs, "evaluate_run", lambda *a, **k: pytest.fail("scored again"))
    assert runs.run_one(suites.VARIANTS["dynflowdrive"], 0, "small", world, out,
                               extra=(*extra, "pdm.velocity_regulariser=jerk")) == jerk  # current: read as it is


def test_a_world_without_test_split_is_refused(tmp_path, tiny_dataset):
    root, _ = tiny_dataset
    with pytest.raises(ValueError, match="no test split; generate the world with world.test_scenes > 0"):
        runs.run_one(suites.VARIANTS["vanilla"], 0, "small", root, tmp_path / "run")


def test_ablate_command_errors_are_one_line(capsys, tmp_path):
    assert main(["ablate", "--seeds", "0", "--out", str(tmp_path)]) == 2
    assert "argument --seeds: must be >= 1, got 0 (see `dynflowdrive ablate --help`)" in capsys.readouterr().err.strip()


def test_main_job_writes_the_report_and_reuses_its_runs(tmp_path, monkeypatch):
    from dynflowdrive.experiments.main_job import main_job

    config = tmp_path / "world.yaml"
    config.write_text(f"world:\n  train_scenes: 1\n  val_scenes: 1\n  test_scenes: 1\n  scene_seconds: 4.0\n"
                      f"  cameras: front\n  workers: 1\ndata:\n  path: {tmp_path / 'data'}\n")
    extra = (*TINY_RUN, f"world_model.latent_cache_dir={tmp_path / 'latents'}")
    report = main_job(config, tmp_path / "main", progress=False, pictures=1, extra=extra, scale="small")
    text = report.read_text()
    lines = text.splitlines()
    assert lines[2].startswith("**Vanilla and DynFlowDrive (Dyn-WM + MS) are one planner here.**")  # by construction
    assert lines[4].startswith("Machine: ") and "torch threads" in lines[4]
    assert lines[6].endswith("from nothing (it read no world, VAE, latents or run of an earlier invocation).")
    record = json.loads((tmp_path / "main" / "main.json").read_text())
    assert record["planners"]["differing"] == 0
    vanilla, flow = record["runs"]["vanilla"], record["runs"]["dfd_recommended"]
    assert flow["test"]["pdm_scored_as"] == vanilla["checkpoint"] and "pdm_scored_as" not in vanilla["test"]
    assert flow["test"]["closed_loop"] == vanilla["test"]["closed_loop"]
    assert "DynFlowDrive (Dyn-WM + MS)'s PDM scores are Vanilla's" in text
    for row in ("| expert | 0.000 | 0.00 |", "| constant velocity |", "| Vanilla |", "| DynFlowDrive (Dyn-WM + MS) |"):
        assert row in text
    assert "## Closed loop on the test split" in text and "![comparison](comparison.png)" in text
    assert "## DynFlowDrive's world model" in text and "world-model health over" in text
    assert "counterfactual ranking" in text and "## One seed against the seed noise" in text
    assert (tmp_path / "main" / "comparison.png").stat().st_size > 5000
    pictures = [line for line in text.splitlines() if line.startswith("![") and "pictures/" in line]
    assert pictures and all((tmp_path / "main" / line.split("(")[1].rstrip(")")).is_file() for line in pictures)
    monkeypatch.setattr("dynflowdrive.train.loop.train", lambda *a, **k: pytest.fail("trained again"))
    text = main_job(config, tmp_path / "main", progress=False, pictures=1, extra=extra, scale="small").read_text()
    assert (f"not from nothing: it read the world, VAE latents ({tmp_path / 'latents'}), the Vanilla run and the "
            "DynFlowDrive (Dyn-WM + MS) run from an earlier invocation.") in text
    with pytest.raises(ValueError, match="holds a run of another config"):
        main_job(config, tmp_path / "main", progress=False, pictures=1, extra=(*extra, "train.lr=0.01"),
                 scale="small")


def test_the_main_report_quotes_the_suites_seed_noise_beside_its_one_seed(tmp_path):
    from dynflowdrive.experiments.main_job import seed_noise

    records = {"vanilla": record(0.6, 0.60), "dfd_recommended": record(0.55, 0.55)}
    vanilla = {"key": "vanilla", "seeds": 3, "test_l2_avg": [0.675, 0.176]}
    converged = {"key": "vanilla", "seeds": 5, "test_l2_avg": [0.265, 0.002]}
    paper = {"key": "dynflowdrive", "seeds": 5,
             "paired_vs_vanilla": {"test_l2_avg": {"mean": 0.001, "ci95": [-0.004, 0.006], "seeds": [0, 1, 2, 3, 4]}}}
    flow = {"key": "dfd_recommended", "seeds": 3,
            "paired_vs_vanilla": {"test_l2_avg": {"mean": -0.012, "ci95": [-0.05, 0.026], "seeds": [0, 1, 2]}}}
    summaries = {"paper_suite_default/summary_default.json": {"components": [vanilla]},
                 "paper_suite_trunk_mlp/summary.json": {"components": [converged, paper]},
                 "recommended_long/summary_recommended.json": {"recommended": [vanilla, flow]}}
    for name, summary in summaries.items():  # where results/ keeps them
        (tmp_path / name).parent.mkdir()
        (tmp_path / name).write_text(json.dumps(summary))
    text = "\n".join(seed_noise(tmp_path, records))
    assert "This job, one seed: DynFlowDrive − vanilla, test L2 avg -0.050 m." in text
    assert "- 300 steps, this job's budget" in text and "vanilla over 3 seeds, test L2 avg 0.675 ± 0.176 m" in text
    assert "vanilla over 5 seeds, test L2 avg 0.265 ± 0.002 m" in text
    assert ("DynFlowDrive (the paper's reading) − vanilla, paired (same seed) over seeds 0, 1, 2, 3, 4: +0.001 m, "
            "95 % t interval [-0.004, +0.006]") in text
    assert "recommended reading − vanilla, paired (same seed) over seeds 0, 1, 2: -0.012 m, 95 % t interval " \
        "[-0.050, +0.026]" in text
    # the job's budget has no DynFlowDrive row: its line has no paired difference
    assert text.count("DynFlowDrive (the paper's reading)") == 1
    for name in list(summaries)[:2]:  # unreadable or missing, and no recommended suite
        (tmp_path / name).write_text("{not json")
    (tmp_path / "recommended_long/summary_recommended.json").unlink()
    assert "`dynflowdrive ablate --suite components`" in "\n".join(seed_noise(tmp_path, records))
    # the repository's own summaries, as the committed report quotes them
    text = "\n".join(seed_noise(Path(__file__).parents[1] / "results", records))
    assert "vanilla over 3 seeds, test L2 avg 0.675 ± 0.176 m" in text
    assert "vanilla over 5 seeds, test L2 avg 0.265 ± 0.002 m" in text
    assert "over seeds 0, 1, 2, 3, 4: +0.001 m, 95 % t interval [-0.003, +0.004]" in text
    assert "recommended reading − vanilla, paired (same seed) over seeds 0, 1, 2: +0.000 m" in text


def test_two_planners_are_one_when_every_tensor_is_equal_bit_for_bit():
    from dynflowdrive.experiments.main_headline import compare_states

    first = {"a": torch.tensor([1.0, 2.0]), "b": torch.zeros(2, 3)}
    same = compare_states(first, {name: tensor.clone() for name, tensor in first.items()})
    assert same.identical and (same.tensors, same.differing, same.largest, same.unshared) == (2, 0, 0.0, 0)
    nudged = compare_states(first, {"a": torch.tensor([1.0, 2.5]), "b": torch.zeros(2, 3)})
    assert not nudged.identical and (nudged.tensors, nudged.differing, nudged.largest) == (2, 1, 0.5)
    # one float32 ulp of 1.0 is a difference too
    above_one = torch.nextafter(torch.tensor([1.0, 2.0]), torch.tensor([2.0, 2.0]))  # (1 + 2^-23, 2)
    ulp = compare_states(first, {"a": above_one, "b": torch.zeros(2, 3)})
    assert ulp.differing == 1 and ulp.largest == pytest.approx(2 ** -23)
    other = compare_states(first, {"a": torch.tensor([1.0, 2.0]), "b": torch.zeros(3, 2), "c": torch.ones(1)})
    assert not other.identical and (other.tensors, other.differing, other.unshared) == (1, 0, 2)  # b and c


def main_records(flow_l2: float, flow_pdms: float) -> dict[str, dict]:
    vanilla = {"val": {"l2_avg": 0.505, "collision_avg": 0.35}, "train_seconds": 126.0, "seconds": 160.0,
               "test": {"l2_avg": 0.506, "collision_avg": 0.29, "pdms": 68.3}}
    flow = {**vanilla, "train_seconds": 543.0, "seconds": 579.0,
            "test": {"l2_avg": flow_l2, "collision_avg": 0.29, "pdms": flow_pdms}}
    return {"vanilla": vanilla, "dfd_recommended": flow}


def test_the_main_report_opens_with_one_planner_the_machine_and_one_duration(tmp_path):
    from dynflowdrive.experiments.main_headline import PlannerDifference, identity_lines, processor

    records = main_records(0.506, 68.3)
    grid = {"features": "grid", "loss_modes": "gt"}
    identity = identity_lines(main_job.MAIN_ROWS, records, PlannerDifference(87, 0, 0.0, 0), grid, 0.0)
    report = main_job.write_report(tmp_path, records, {}, [], {"total": 1334.4}, "dynflowdrive main",
                                   results=tmp_path, identity=identity, reused=())
    lines = report.read_text().splitlines()
    assert lines[2].startswith("**Vanilla and DynFlowDrive (Dyn-WM + MS) are one planner here.** Their "
                               "checkpoints' 87 planner tensors are equal bit for bit, so the two rows agree to "
                               "every digit.")
    assert "its world latent is the frozen VAE's grid and L_rec and L_flow are taught on the logged trajectory" \
        in lines[2]
    assert "; and n* stays the L2-closest mode (it leaves it in 0.0 % of the val samples" in lines[2]
    assert lines[2].endswith("DynFlowDrive (Dyn-WM + MS) trains Vanilla's planner, here in 4.3x Vanilla's training "
                             "time (543 s against 126 s).")
    assert lines[4] == f"Machine: {processor()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}."
    assert processor() and "model name" not in processor()
    assert lines[6] == ("Duration: 1,334 s (22.2 min), the wall clock of this invocation, from nothing (it read no "
                        "world, VAE, latents or run of an earlier invocation).")
    assert sum(line.startswith("Duration:") for line in lines) == 1
    # the rows' digits are as before
    assert "| DynFlowDrive (Dyn-WM + MS) | 0.506 | 0.29 | 68.3 | 0.505 | 0.35 |" in lines
    # two planners: no such sentence, but by how much they differ
    records = main_records(0.494, 69.0)
    identity = identity_lines(main_job.MAIN_ROWS, records, PlannerDifference(87, 40, 0.0123, 0), grid, 0.0)
    reused = ("the world", "the Vanilla run")
    text = main_job.write_report(tmp_path, records, {}, [], {"total": 504.0}, "dynflowdrive main",
                                 results=tmp_path, identity=identity, reused=reused).read_text()
    assert "one planner" not in text and "bit for bit" not in text
    assert text.splitlines()[2] == ("**Vanilla and DynFlowDrive (Dyn-WM + MS) are two planners**: 40 of their 87 "
                                    "planner tensors differ, by at most 0.0123; DynFlowDrive (Dyn-WM + MS) − "
                                    "Vanilla: test L2 avg -0.012 m, test PDMS +0.7. DynFlowDrive (Dyn-WM + MS) "
                                    "trained in 4.3x Vanilla's training time (543 s against 126 s).")
    assert ("Duration: 504 s (8.4 min), the wall clock of this invocation, not from nothing: it read the world "
            "and the Vanilla run from an earlier invocation.") in text
    # the same weights under another reading: the generic reason, and no n* figure without a health section
    lines = identity_lines(main_job.MAIN_ROWS, records, PlannerDifference(3, 0, 0.0, 0), {"features": "vae"})
    assert "digit. The world model did not reach the planner's weights; and n* stays the L2-closest mode. " in lines[0]


def test_run_lock_excludes_a_second_process_and_is_taken_over_from_a_dead_one(tmp_path):
    import os
    import subprocess
    import sys

    from dynflowdrive.experiments.runs import run_lock

    with run_lock(tmp_path / "a") as mine:
        assert mine and (tmp_path / "a" / ".lock").read_text() == str(os.getpid())
        with run_lock(tmp_path / "a") as other:  # held: the run is busy, even to this process
            assert not other
    assert not (tmp_path / "a" / ".lock").exists()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / ".lock").write_text("999999999")  # a file left behind, no holder
    with run_lock(tmp_path / "b") as mine:
        assert mine
    # a finished run too is busy while another process holds it (its world-health figures come after the metrics)
    (tmp_path / "b" / "metrics.json").write_text("{}")
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom pathlib import Path\nfrom dynflowdrive.experiments.runs import run_lock\n"
        f"with run_lock(Path({str(tmp_path / 'b')!r})) as mine:\n    print(mine, flush=True)\n    time.sleep(60)")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "True"
        with run_lock(tmp_path / "b") as mine:
            assert not mine
        holder.kill()  # SIGKILL: no cleanup, the kernel frees the lock
        holder.wait()
        with run_lock(tmp_path / "b") as mine:
            assert mine
    finally:
        holder.kill()
        holder.wait()


def test_tables_only_trains_nothing_and_says_what_is_missing(world, tmp_path, monkeypatch):
    monkeypatch.setattr("dynflowdrive.train.loop.train", lambda *a, **k: pytest.fail("trained"))
    text = runs.ablate("components", 2, "small", world, tmp_path, progress=False, train=False).read_text()
    assert "**14 of the 14 runs are not finished yet**" in text  # 7 variants (with the lr grid) x 2 seeds


def test_a_vae_folder_of_another_architecture_is_refused(tmp_path, monkeypatch):
    folder = tmp_path / "vae"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    record = {"vae": {"block_out_channels": [32, 64], "layers_per_block": 1, "latent_channels": 4,
                      "norm_num_groups": 32, "mid_block_attention": False}}
    (folder / "pretrain_vae.json").write_text(json.dumps(record))
    monkeypatch.setattr("dynflowdrive.train.pretrain_vae.pretrain_vae", lambda *a, **k: pytest.fail("pretrained"))
    same = compose_config(["experiment=dfd_recommended", f"world_model.vae_path={folder}"])
    runs.ensure_vae(same, tmp_path, progress=False)  # the folder's VAE fits: kept
    other = compose_config(["experiment=dfd_recommended", f"world_model.vae_path={folder}",
                            "vae.block_out_channels=[16,32]", "vae.norm_num_groups=16"])
    with pytest.raises(ValueError, match=r"pretrain_vae.json: the VAE there was pretrained with block_out_channels "
                                         r"\[32, 64\], the config asks for \[16, 32\]"):
        runs.ensure_vae(other, tmp_path, progress=False)


def test_a_run_from_before_a_new_switch_still_matches(tmp_path):
    from dynflowdrive.config import config_to_dict

    config = suites.run_config(suites.VARIANTS["dynflowdrive"], "small", 0)
    stored = config_to_dict(config)
    del stored["world_model"]["feature_training"]  # a run made before the switch existed
    weights = tmp_path / "last.safetensors"
    weights.with_suffix(".json").write_text(json.dumps({"config": stored}))
    runs.check_same_config(tmp_path, {"checkpoint": str(weights)}, config)
    stored["data"]["path"], stored["data"]["workers"] = "elsewhere/synthetic", 0  # moved data, read otherwise
    stored["pdm"]["velocity_regulariser"] = "jerk"  # scored otherwise
    weights.with_suffix(".json").write_text(json.dumps({"config": stored}))
    runs.check_same_config(tmp_path, {"checkpoint": str(weights)}, config)  # still the same run
    stored["world_model"]["alpha"] = 0.5
    weights.with_suffix(".json").write_text(json.dumps({"config": stored}))
    with pytest.raises(ValueError, match=r"differs in world_model.alpha"):
        runs.check_same_config(tmp_path, {"checkpoint": str(weights)}, config)


def test_the_recommended_config_is_the_papers_reading_with_the_recommended_switches():
    recommended = compose_config(["experiment=dfd_recommended"])
    switches = ["world_model.features=grid", "world_model.loss_modes=gt"]
    assert recommended == compose_config(["experiment=dynflowdrive", *switches])
    assert (recommended.world_model.features, recommended.world_model.loss_modes) == ("grid", "gt")
    # the paper's tables run its literal reading, the experiment of that name; the main job the recommended one
    assert compose_config(["experiment=dynflowdrive"]).world_model.features == "vae"
    assert main_job.MAIN_ROWS[1][1] == "dfd_recommended"
    # the live reading is the last lever of the live suite, on the recommended reading
    live = compose_config(["experiment=dfd_live_warp_pixels"])
    assert live == compose_config(["experiment=dfd_live_warp_depth", "world_model.warp_depth=ground",
                                   "world_model.warp_source=pixels", "world_model.cache_latents=true"])
    assert (live.world_model.ego_warp, live.world_model.warp_source) == (True, "pixels")


def test_the_recommended_suite_runs_past_the_first_epoch_with_its_component_rows(tmp_path):
    keys = suite_variants(suites.SUITES["recommended"])
    assert keys == ["vanilla", "dfd_recommended", "dyn_wm_recommended", "ms_recommended", "dynflowdrive"]
    configs = {key: suites.run_config(suites.VARIANTS[key], "long", seed=1) for key in keys}
    train = configs["vanilla"].train
    assert train.max_steps * train.batch_size > 4000  # the default world's 4,000 train key frames
    for key in ("dfd_recommended", "dyn_wm_recommended", "ms_recommended"):
        world = configs[key].world_model
        assert (world.features, world.loss_modes, world.vae_path) == ("grid", "gt", "runs/vae_main"), key
    assert configs["dyn_wm_recommended"].selection.criterion == "none"
    assert configs["ms_recommended"].world_model.planner_gradient is False
    assert configs["dynflowdrive"].world_model.features == "vae"
    health = {key: 0.5 for key in reports.HEALTH_KEYS}
    results = {"dfd_recommended": [record(1.0, 0.8) | {"world_health": health}]}
    path = reports.write_health_table(tmp_path, results, suites.HEALTH_SUITES["recommended"], "recommended")
    assert path.name == "world_health_recommended.md" and (tmp_path / "world_health_recommended.json").is_file()
    assert "| Dyn-WM + MS (DynFlowDrive) | 0.800 | 0.5 |" in path.read_text()


def test_the_live_suite_adds_one_lever_per_row_on_the_recommended_reading():
    keys = suite_variants(suites.SUITES["live"])
    assert keys == ["vanilla", "dfd_recommended", "dfd_conv", "dfd_live", "dfd_live_cf", "dfd_live_cf_spread",
                    "dfd_live_warp", "dfd_live_warp_latent", "dfd_live_warp_depth", "dfd_live_warp_pixels"]
    configs = [suites.run_config(suites.VARIANTS[key], "long", seed=0) for key in keys[1:]]
    assert [config.selection.normalise for config in configs] == ["none"] * 4 + ["spread"] * 5
    assert [config.world_model.ego_warp for config in configs] == [False] * 5 + [True] * 4
    assert [config.world_model.warp_source for config in configs[-4:]] == ["grid", "latent", "latent", "pixels"]
    assert [config.world_model.warp_depth for config in configs[-4:]] == ["ground", "ground", "learned", "ground"]
    assert all(config.world_model.counterfactuals == 4 for config in configs[-5:])
    worlds = [config.world_model for config in configs[:4]]
    levers = [("field", "grid", "alpha", "target", "zero_time_share", "counterfactuals")]
    values = [tuple(getattr(world, name) for name in levers[0]) for world in worlds]
    assert values == [("transformer", (2, 4), 0.1, "displacement", 0.0, 0),
                      ("conv", (4, 7), 0.0, "velocity", 0.0, 0),
                      ("conv", (4, 7), 0.0, "velocity", 0.5, 0),
                      ("conv", (4, 7), 0.0, "velocity", 0.5, 4)]
    assert all((world.features, world.loss_modes) == ("grid", "gt") for world in worlds)
    assert "live" in suites.HEALTH_SUITES  # its runs get their world-health figures


def test_a_suite_other_than_paper_keeps_its_own_tables(tmp_path):
    table = suites.SUITES["features"][0]
    results = {"vanilla": [record(0.5, 0.6)], "dfd_grid": [record(0.4, 0.5)]}
    path = reports.write_results(tmp_path, (table,), results, "# header\n", "features")
    assert path.name == "tables_features.md" and (tmp_path / "summary_features.json").is_file()
    assert not (tmp_path / "tables.md").exists() and "Ordering" not in path.read_text()


def test_the_health_suite_sets_each_switch_and_tabulates_the_health_figures(tmp_path):
    keys = suite_variants(suites.SUITES["health"])
    assert keys[:2] == ["vanilla", "dynflowdrive"] and len(keys) == len(set(keys)) == 12
    counterfactual = suites.run_config(suites.VARIANTS["dfd_grid_cf"], "main", seed=0).world_model
    assert (counterfactual.features, counterfactual.loss_modes, counterfactual.counterfactuals) == ("grid", "gt", 4)
    combined = suites.run_config(suites.VARIANTS["dfd_grid_gt_spread"], "main", seed=0)
    assert (combined.world_model.features, combined.world_model.loss_modes, combined.selection.normalise) == (
        "grid", "gt", "spread")
    assert combined.world_model.vae_path == "runs/vae_main"
    health = {key: 0.5 for key in reports.HEALTH_KEYS}
    results = {"vanilla": [record(1.0, 1.0) | {"world_health": None}],
               "dfd_gt": [record(1.0, 0.8) | {"world_health": health | {"counterfactual_ranking": 0.7}},
                          record(1.0, 0.6, seed=1) | {"world_health": health | {"counterfactual_ranking": 0.9}}]}
    text = reports.write_health_table(tmp_path, results, suites.HEALTH_SUITES["health"]).read_text()
    assert "| Vanilla | 1.000 | — | — |" in text
    row = next(line for line in text.splitlines() if line.startswith("| + teacher-forced"))
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    # mean ± sample std over the two seeds (0.6 and 0.8; 0.7 and 0.9)
    assert cells[1] == "0.700 ± 0.141"
    assert cells[2 + reports.HEALTH_KEYS.index("counterfactual_ranking")] == "0.8 ± 0.141"
    assert cells[-1] == "2"
    figures = json.loads((tmp_path / "world_health.json").read_text())["runs"]
    assert [run["world_health"]["counterfactual_ranking"] for run in figures["dfd_gt"]] == [0.7, 0.9]


def test_the_paper_suite_gives_table_3_every_seed_and_tables_4_and_5_three():
    counts = suites.variant_seeds(SUITES["paper"], 5)
    assert counts["vanilla"] == counts["dynflowdrive"] == counts["static_wm"] == counts["ms_only"] == 5  # Table 3
    assert counts["vanilla_lr0.0015"] == 5  # the retuned baseline's grid
    assert counts["dyn_wm_scene"] == counts["k1"] == counts["k10"] == counts["select_rec"] == 3  # Tables 4, 5
    assert suites.variant_seeds(SUITES["paper"], 2)["k1"] == 2
    # a run shared with Table 3 (Dyn-WM) counts its first three seeds in Table 4, all five in Table 3
    results = {key: [record(0, 1.0 + s, seed=s) for s in range(n)] for key, n in counts.items()}
    summary = summarise(SUITES["paper"], results)
    dyn_wm = {table: next(r for r in rows if r["key"] == "dyn_wm") for table, rows in summary.items()
              if any(r["key"] == "dyn_wm" for r in rows)}
    assert dyn_wm["components"]["seeds"] == 5 and dyn_wm["world_model"]["seeds"] == 3
    assert dyn_wm["world_model"]["test_l2_avg"][0] == pytest.approx(2.0)  # seeds 0-2: 1, 2, 3
    assert dyn_wm["world_model"]["paired_vs_vanilla"]["test_l2_avg"]["seeds"] == [0, 1, 2]


def test_pdm_subscores_are_summarised_per_row_and_tabulated():
    def scored(seed: int, nc: float) -> dict:
        run = record(0.5, 0.5, seed=seed)
        run["test"].update(pdms=80.0 + seed, pdm_subscores={"nc": nc, "dac": 90.0, "ttc": 85.0, "ep": 70.0, "c": 100.0})
        return run

    table = Table("t", "t", (("Vanilla", "vanilla"), ("DFD", "dynflowdrive")))
    dfd = [scored(0, 96.0), scored(1, 98.0)]
    for run, pdms in zip(dfd, (82.0, 80.0), strict=True):
        run["test"]["pdms"] = pdms
    rows = summarise((table,), {"vanilla": [scored(0, 96.0), scored(1, 98.0)], "dynflowdrive": dfd})["t"]
    assert rows[0]["test_pdm_subscores"]["nc"] == pytest.approx((97.0, 2 ** 0.5))
    assert rows[0]["per_seed"][1]["test_pdm_subscores"]["nc"] == 98.0
    text = reports.markdown_tables((table,), {"t": rows})
    assert "| variant | PDMS | NC | DAC | TTC | EP | C |" in text
    # the paired PDMS column: seeds 0 and 1 give +2 and -1 against vanilla's 80 and 81
    assert "| +0.00 [+0.00, +0.00] (2) | +0.5 [-18.6, +19.6] (2) | — |" in text
    assert "| Vanilla | 80.5 ± 0.7 | 97.0 ± 1.4 | 90.0 ± 0.0 | 85.0 ± 0.0 | 70.0 ± 0.0 | 100.0 ± 0.0 |" in text


def scale_file(folder, name: str, body: str) -> tuple:
    """A folder of one's own group files holding ``scale/NAME.yaml``: the package's scale small with ``body``."""
    (folder / "scale").mkdir(parents=True)
    (folder / "scale" / f"{name}.yaml").write_text(f"# @package _global_\ndefaults:\n  - small\n  - _self_\n{body}")
    return (folder,)


def test_the_trunk_scale_trains_its_donor_once_and_every_run_takes_over_its_frozen_trunk(world, tmp_path,
                                                                                          monkeypatch):
    from safetensors.torch import load_file

    own = scale_file(tmp_path / "configs", "tiny_trunk", "train: {max_steps: 2, refine_epochs: 1}\n"
                     "model: {refine: true}\nprepare: {trunk: {scale: small, seed: 0}}\n")
    assert suites.compose_run("vanilla", "small", 0).prepare == {}
    prepare = suites.compose_run("vanilla", "tiny_trunk", 0, config_dirs=own).prepare
    assert prepare == {"trunk": {"scale": "small", "seed": 0}}
    overrides = runs.prepared_overrides(prepare, world, tmp_path, progress=False, config_dirs=own)
    donor = tmp_path / "trunk" / "seed0" / "checkpoints" / "last.safetensors"
    assert overrides == (f"model.trunk={donor}", f"model.trunk_cache_dir={tmp_path / 'trunk_cache'}")
    record = runs.run_one("vanilla", 1, "tiny_trunk", world, tmp_path / "run", pdm=False, extra=overrides,
                          config_dirs=own)
    trained, given = load_file(record["checkpoint"]), load_file(str(donor))
    trunk = [name for name in given if name.startswith(("encoder.backbone.", "encoder.projection."))]
    assert trunk and all(torch.equal(trained[name], given[name]) for name in trunk)
    assert not torch.equal(trained["encoder.scene_queries"], given["encoder.scene_queries"])
    assert "refine_head.net.0.weight" in trained
    monkeypatch.setattr("dynflowdrive.train.loop.train", lambda *a, **k: pytest.fail("the donor was trained again"))
    assert runs.prepared_overrides(prepare, world, tmp_path, progress=False) == overrides
    with runs.run_lock(tmp_path / "trunk" / "seed0") as mine:  # another process holds it: a finished donor is read
        assert mine and runs.prepared_overrides(prepare, world, tmp_path, progress=False) == overrides


def test_the_mlp_prior_scale_trains_its_ego_mlp_once_and_every_run_starts_from_it(world, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    from dynflowdrive.model.ego_mlp import RECIPES

    own = scale_file(tmp_path / "configs", "tiny_mlp", "train: {max_steps: 2}\nmodel: {ego_prior: true}\n"
                     "prepare: {ego_mlp: {scale: tiny_mlp, seed: 0, recipe: tuned}}\n")
    prepare = suites.compose_run("vanilla", "tiny_mlp", 0, config_dirs=own).prepare
    overrides = runs.prepared_overrides(prepare, world, tmp_path, progress=False, config_dirs=own)
    mlp = tmp_path / "ego_mlp" / "seed0" / "ego_mlp.safetensors"
    assert overrides == (f"model.ego_prior_mlp={mlp}",)
    assert json.loads(mlp.with_suffix(".json").read_text())["recipe"]["steps"] == RECIPES["tuned"].steps
    record = runs.run_one("vanilla", 1, "tiny_mlp", world, tmp_path / "run", pdm=False, extra=overrides,
                          config_dirs=own)
    trained, given = load_file(record["checkpoint"]), load_file(str(mlp))
    assert all(torch.equal(trained[f"decoder.prior_mlp.{name}"], given[name]) for name in given)
    monkeypatch.setattr("dynflowdrive.model.ego_mlp.train_ego_mlp", lambda *a, **k: pytest.fail("trained again"))
    assert runs.prepared_overrides(prepare, world, tmp_path, progress=False, config_dirs=own) == overrides
    with runs.run_lock(mlp.parent) as mine:  # another process holds it: the finished MLP is read all the same
        assert mine and runs.prepared_overrides(prepare, world, tmp_path, progress=False,
                                                config_dirs=own) == overrides


def test_the_bar_chart_adds_a_pdms_panel_when_every_row_has_it(tmp_path):
    from PIL import Image

    table = Table("t", "t", (("Vanilla", "vanilla"), ("DFD", "dynflowdrive")))
    plain = summarise((table,), {"vanilla": [record(0.5, 0.5)], "dynflowdrive": [record(0.4, 0.4)]})["t"]
    scored = [dict(row, test_pdms=(80.0, 0.0)) for row in plain]
    widths = [Image.open(reports.bar_chart(table, rows, tmp_path / f"{name}.png")).size[0]
              for name, rows in (("plain", plain), ("scored", scored), ("mixed", [scored[0], plain[1]]))]
    assert widths[1] > widths[0] == widths[2]  # a third panel only when every row is scored
    seeds = {"vanilla": [record(0.5, 0.5, seed=0), record(0.5, 0.6, seed=1)],
             "dynflowdrive": [record(0.4, 0.45, seed=0), record(0.4, 0.5, seed=1)]}
    paired = summarise((table,), seeds)["t"]
    assert paired[1]["paired_vs_vanilla"]["test_l2_avg"]["ci95"] is not None
    heights = [Image.open(reports.bar_chart(table, rows, tmp_path / f"{name}.png")).size[1]
               for name, rows in (("one_seed", plain), ("paired", paired))]
    assert heights[1] > heights[0]  # the paired differences get a line of panels of their own


def test_only_trains_the_named_rows_and_reads_the_others(world, tmp_path, monkeypatch):
    trained = []

    def fake_run(variant, seed, scale, data_root, folder, pdm=True, extra=(), config_dirs=()):
        trained.append((variant, seed))
        return {**record(0.5, 0.5, seed=seed), "seconds": 1.0}

    monkeypatch.setattr(runs, "run_one", fake_run)
    monkeypatch.setattr(runs, "run_health", lambda *a: None)
    runs.ablate("recommended", 2, "small", world, tmp_path, pdm=False, progress=False, only=("dfd_recommended",))
    assert trained == [("dfd_recommended", 0), ("dfd_recommended", 1)]
    with pytest.raises(UserError, match="--only vanila: not a row of suite 'recommended'; its rows: vanilla, "):
        runs.ablate("recommended", 2, "small", world, tmp_path, progress=False, only=("vanila",))
