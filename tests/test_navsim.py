"""The NavSim setting: closed-loop evaluation, the LiDAR branch, the navsim experiment configs and the NavSim agent.

The agent's plain functions run on our canonical Samples; the navsim-based classes run against a minimal
stand-in of the devkit's interface (``fake_navsim``), since navsim is not on the package index.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import pathlib
import sys
import types
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from dynflowdrive.cli import main
from dynflowdrive.compose import compose_config
from dynflowdrive.config import ConfigError, DataConfig, WorldConfig
from dynflowdrive.data import navsim as navsim_data
from dynflowdrive.data.loader import make_loader
from dynflowdrive.data.sample import GO_STRAIGHT, TURN_LEFT, TURN_RIGHT, collate
from dynflowdrive.data.synthetic import logs
from dynflowdrive.data.synthetic.dataset import SyntheticDataset
from dynflowdrive.data.synthetic.generate import generate_dataset
from dynflowdrive.data.synthetic.lidar import bev_histogram
from dynflowdrive.data.synthetic.logs import SyntheticLogs, pdm_logs
from dynflowdrive.errors import UserError
from dynflowdrive.evaluation import navsim_agent
from dynflowdrive.evaluation.evaluate import evaluate_open_loop, expert
from dynflowdrive.metrics import pdm
from dynflowdrive.metrics.closed_loop import extend_to_pdm_horizon
from dynflowdrive.model.anchors import compute_anchors
from dynflowdrive.model.planner import Planner, build_planner
from dynflowdrive.train.checkpoint import save_checkpoint
from tests.fakes import arc, expert_trajectory, score_trajectories

NAVSIM_WORLD = dataclasses.replace(WorldConfig(), train_scenes=1, val_scenes=1, scene_seconds=4.0, workers=1,
                                   cameras="front3", lidar=True)
NAVSIM_DATA = DataConfig(num_future=8, workers=0)
SMALL = ["model.anchors=learned", "model.num_modes=4", "model.width=32", "model.feedforward=64",
         "model.scene_queries=4", "model.encoder_layers=1", "model.decoder_layers=1", "model.heads=2"]


@pytest.fixture(scope="module")
def navsim_world(tmp_path_factory):
    """One 4-second train and one val scene of the NavSim setting's world: 3 front cameras and LiDAR."""
    root = tmp_path_factory.mktemp("navsim") / "world"
    generate_dataset(root, NAVSIM_WORLD, seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def samples(navsim_world):
    dataset = SyntheticDataset(navsim_world, "val", NAVSIM_DATA)
    return [dataset[i] for i in range(3)]


def small_config(*extra: str):
    return compose_config(["experiment=navsim", *SMALL, *extra])


# ---------------------------------------------------------------------------------------- closed loop
def test_horizon_extension_continues_the_last_step():
    t = 0.5 * np.arange(1, 9)
    straight = np.stack([7.0 * t, np.zeros(8), np.zeros(8)], axis=1)[None]
    np.testing.assert_allclose(extend_to_pdm_horizon(straight[:, :6]), straight, atol=1e-12)
    circle = arc(0.05, 8.0, 8)[None].astype(np.float64)  # 8 m/s on a 20 m radius: stays on the circle
    exact = arc(0.05, 8.0, 8)[None].astype(np.float64)
    np.testing.assert_allclose(extend_to_pdm_horizon(circle[:, :6]), exact, atol=1e-5)
    stop = np.zeros((1, 6, 3))
    stop[0, :, 0] = [2.0, 3.0, 3.5, 3.5, 3.5, 3.5]
    np.testing.assert_allclose(extend_to_pdm_horizon(stop)[0, 6:, 0], 3.5)
    single = extend_to_pdm_horizon(np.array([[[1.0, 0.0, 0.0]]]))  # T = 1: the step from the ego at t
    np.testing.assert_allclose(single[0, :, 0], np.arange(1, 9))
    ten = np.random.default_rng(0).normal(size=(2, 10, 3))
    np.testing.assert_array_equal(extend_to_pdm_horizon(ten), ten[:, :8])
    with pytest.raises(ValueError, match=r"\(B, T >= 1, 3\), got \(6, 3\)"):
        extend_to_pdm_horizon(np.zeros((6, 3)))


@pytest.fixture(scope="module")
def expert_closed_loop(default_subset):
    """The expert's metrics with the PDM score on the default world's two val scenes at NavSim's T = 8."""
    dataset = SyntheticDataset(default_subset, "val", NAVSIM_DATA)
    logs, _ = pdm_logs(dataset)
    metrics = evaluate_open_loop(make_loader(dataset, 16, shuffle=False, workers=0), expert, progress=False,
                                 closed_loop=logs)
    return metrics, dataset, default_subset


def test_evaluate_reports_the_pdm_score_of_every_sample(expert_closed_loop):
    metrics, dataset, default_subset = expert_closed_loop
    closed = metrics["closed_loop"]
    assert closed["version"] == "v1.1" and closed["scenes"] == len(dataset) == 80
    assert closed["horizon"] == "as planned: 8 waypoints over 4 s"
    rows = metrics["closed_loop_per_scene"]
    assert [row["token"] for row in rows] == [dataset[i].meta["token"] for i in range(len(dataset))]
    for key in pdm.SCORE_KEYS:  # the dataset figure is the mean of the per-scene ones, x 100
        assert closed[key] == pytest.approx(100 * np.mean([row[key] for row in rows]), abs=1e-4)
    # one sample by hand: the logged 8 poses scored on the scene built from the log
    sample = dataset[5]
    with np.load(default_subset / sample.meta["scene"] / "log.npz") as log:
        arrays = {key: log[key] for key in log.files}
    map_data = json.loads((default_subset / sample.meta["scene"] / "map.json").read_text())
    step = int(arrays["keyframe_steps"][sample.meta["keyframe"]])
    by_hand = score_trajectories(logs.build_scene_from_log(arrays, map_data, step),
                                     expert_trajectory(arrays, step)[None]).row(0)
    for key in pdm.SCORE_KEYS:
        assert rows[5][key] == pytest.approx(by_hand[key], abs=1e-4), key
    assert SyntheticLogs(default_subset).scene(sample.meta).agent_boxes.shape[0] == pdm.NUM_FRAMES


def test_a_second_planner_reuses_the_scenes_references(expert_closed_loop, monkeypatch):
    metrics, dataset, default_subset = expert_closed_loop
    from dynflowdrive.metrics import pdm_reference

    monkeypatch.setattr(pdm_reference, "reference_trajectory", lambda scene: pytest.fail("planned again"))
    logs, _ = pdm_logs(dataset)
    again = evaluate_open_loop(make_loader(dataset, 16, shuffle=False, workers=0), expert, progress=False,
                               closed_loop=logs)
    assert again["closed_loop_per_scene"] == metrics["closed_loop_per_scene"]


def test_pdm_is_skipped_without_scene_logs():
    logs, note = pdm_logs([])  # any source of samples that is not the stored synthetic world
    assert logs is None and "skipped" in note and "list" in note


def test_cli_writes_the_pdm_score_next_to_the_open_loop_metrics(tiny_dataset, tmp_path, capsys):
    root, _ = tiny_dataset
    out = tmp_path / "cv.json"
    assert main(["evaluate", "--planner", "constant_velocity", "--data", str(root), "--out", str(out),
                 "--quiet"]) == 0
    metrics = json.loads(out.read_text())
    assert set(metrics) >= {"open_loop", "closed_loop", "closed_loop_per_scene", "per_command"}
    assert metrics["closed_loop"]["horizon"].startswith("extended from 6 waypoints (3 s) to 8 (4 s)")
    assert "PDMS" in capsys.readouterr().out
    assert main(["evaluate", "--planner", "constant_velocity", "--data", str(root), "--out", str(out), "--quiet",
                 "--no-pdm"]) == 0
    metrics = json.loads(out.read_text())
    assert "closed_loop" not in metrics and metrics["closed_loop_note"] == "PDM score skipped (--no-pdm)"


# ---------------------------------------------------------------------------------------- the setting
def test_navsim_configs_state_the_setting():
    for name in ("navsim", "navsim_dynflowdrive"):
        config = compose_config([f"experiment={name}"])
        assert (config.world.cameras, config.world.lidar, config.model.lidar) == ("front3", True, True)
        assert (config.data.num_future, config.model.num_modes, config.model.anchors) == (8, 256, "kmeans")
        assert (config.train.batch_size, config.train.lr, config.train.weight_decay) == (16, 1e-4, 0.0)
        assert (config.train.warmup_steps, config.train.min_lr_ratio) == (0, 1.0)  # a constant rate
    assert compose_config(["experiment=navsim_dynflowdrive"]).world_model.kind == "flow"
    with pytest.raises(ConfigError, match="model.lidar needs world.lidar: true"):
        compose_config(["experiment=navsim", "world.lidar=false"])
    with pytest.raises(ConfigError, match="world_model.features 'scene'.*model.lidar"):
        compose_config(["experiment=navsim_dynflowdrive", "world_model.features=scene"])


def test_global_anchors_give_every_command_the_same_256_poses():
    rng = np.random.default_rng(0)
    trajectories = np.stack([arc(k, v, 8) for k, v in zip(rng.uniform(-0.04, 0.04, 600), rng.uniform(0, 12, 600),
                                                           strict=True)])
    anchors = compute_anchors(trajectories, rng.integers(0, 3, 600), 256, per_command=False, seed=0)
    assert anchors.shape == (3, 256, 8, 3)
    np.testing.assert_array_equal(anchors[0], anchors[2])
    assert np.abs(anchors[..., 2]).max() > 0.1  # headings are part of each anchor


def test_lidar_histogram_by_hand_and_from_the_world(samples):
    points = np.array([[31.9, 31.9, 1.0], [0.1, -0.1, 1.0], [0.1, -0.1, 1.0], [0.1, -0.1, 0.1], [40.0, 0.0, 1.0]])
    bev = bev_histogram(points, size=128)  # 0.5 m cells: row = floor((32 - x) / 0.5), col = floor((32 - y) / 0.5)
    assert bev[0, 0, 0] == pytest.approx(0.2) and bev[0, 63, 64] == pytest.approx(0.4)  # the ground point is out
    assert bev.sum() == pytest.approx(0.6)
    assert samples[0].lidar_bev.shape == (1, 128, 128) and samples[0].lidar_bev.max() > 0


def test_lidar_branch_changes_the_plan_and_is_absent_when_off(samples):
    torch.manual_seed(0)
    config = small_config()
    planner = build_planner(config.model, 8).eval()
    batch = collate(samples)
    with torch.no_grad():
        base = planner.forward_batch(batch).all_trajectories
        changed = dataclasses.replace(batch, lidar_bev=torch.flip(batch.lidar_bev, dims=[-1]))
        assert (planner.forward_batch(changed).all_trajectories - base).abs().max() > 1e-3
        other = dataclasses.replace(batch, images=torch.flip(batch.images, dims=[-1]))
        assert (planner.forward_batch(other).all_trajectories - base).abs().max() > 1e-3
    assert any(name.startswith("encoder.lidar.") for name in planner.state_dict())
    with pytest.raises(ValueError, match="batch has none: use data generated with world.lidar: true"):
        planner.forward_batch(dataclasses.replace(batch, lidar_bev=None))
    off = Planner(dataclasses.replace(config.model, lidar=False), 8)
    assert off.encoder.lidar is None and not any("lidar" in name for name in off.state_dict())
    with pytest.raises(ValueError, match="lidar_bev must be given exactly when model.lidar is true"):
        off(batch.images, batch.intrinsics, batch.extrinsics, batch.command, lidar_bev=batch.lidar_bev)
    off.forward_batch(batch)  # the raster in the batch is simply not read


def test_navsim_setting_trains_a_few_steps(navsim_world, tmp_path):
    from dynflowdrive.train.loop import train

    config = small_config("train.max_steps=3", "train.batch_size=2", "train.accelerator=cpu")
    weights = train(config, tmp_path / "run", SyntheticDataset(navsim_world, "train", NAVSIM_DATA), None,
                    verbose=False)
    assert weights.exists()


# ---------------------------------------------------------------------------------------- the agent
def test_agent_features_of_a_sample_plan_like_the_planner(samples):
    torch.manual_seed(0)
    agent = navsim_agent.AgentCore(small_config()).eval()
    settings = agent.settings
    assert settings.cameras == ("cam_f0", "cam_r0", "cam_l0") and settings.lidar_size == 128
    features = [navsim_data.features_from_sample(sample, settings) for sample in samples]
    assert set(features[0]) == {"images", "intrinsics", "extrinsics", "ego_status", "command", "lidar_bev"}
    batched = {key: torch.stack([f[key] for f in features]) for key in features[0]}
    with torch.no_grad():
        plan = agent(batched)["trajectory"]
        expected = agent.planner.forward_batch(collate(samples)).best_trajectory
    assert plan.shape == (3, 8, 3)
    torch.testing.assert_close(plan, expected, rtol=0, atol=0)


def fake_agent_input(sample, scale: int = 1):
    """NavSim's AgentInput (two frames) that shows what ``sample`` shows; images ``scale`` x larger."""
    ns = types.SimpleNamespace
    cameras = {name: ns(image=None) for name in navsim_data.ALL_CAMERAS}
    for v, name in enumerate(navsim_data.NAVSIM_RIGS["front3"]):
        image = sample.images[v].transpose(1, 2, 0).repeat(scale, axis=0).repeat(scale, axis=1)
        intrinsics = np.diag([scale, scale, 1.0]) @ sample.intrinsics[v]
        cameras[name] = ns(image=image, intrinsics=intrinsics, sensor2lidar_rotation=sample.extrinsics[v, :3, :3],
                           sensor2lidar_translation=sample.extrinsics[v, :3, 3], distortion=np.zeros(5))
    counts = np.rint(sample.lidar_bev[0] * 5).astype(int)  # the histogram as points at the cells' centres
    rows, cols = np.nonzero(counts)
    rows, cols = np.repeat(rows, counts[rows, cols]), np.repeat(cols, counts[rows, cols])
    xyz = np.stack([32.0 - 0.5 * (rows + 0.5), 32.0 - 0.5 * (cols + 0.5), np.ones(len(rows))])
    lidar_pc = np.concatenate([xyz, np.zeros((3, len(rows)))])  # (6, N): x, y, z, intensity, ring, id
    vx, vy, ax, ay, yaw_rate = sample.ego_status
    one_hot = np.zeros(4, int)
    one_hot[{TURN_LEFT: 0, GO_STRAIGHT: 1, TURN_RIGHT: 2}[sample.command]] = 1
    past = ns(ego_pose=np.array([-vx * 0.5, 0.0, -yaw_rate * 0.5]), ego_velocity=np.array([vx, vy]),
              ego_acceleration=np.array([ax, ay]), driving_command=one_hot)
    now = ns(ego_pose=np.zeros(3), ego_velocity=np.array([vx, vy]), ego_acceleration=np.array([ax, ay]),
             driving_command=one_hot)
    frame = ns(**cameras)
    return ns(ego_statuses=[past, now], cameras=[frame, frame], lidars=[ns(lidar_pc=None), ns(lidar_pc=lidar_pc)])


def test_navsim_inputs_become_the_features_of_the_same_sample(samples):
    settings = navsim_data.agent_settings(small_config())
    for sample in samples:
        from_navsim = navsim_data.features_from_agent_input(fake_agent_input(sample), settings)
        from_sample = navsim_data.features_from_sample(sample, settings)
        for key in ("images", "intrinsics", "extrinsics", "command"):
            torch.testing.assert_close(from_navsim[key], from_sample[key], rtol=0, atol=1e-6, msg=key)
        # the stored raster is float16: 0.2 per point reads 0.19995
        torch.testing.assert_close(from_navsim["lidar_bev"], from_sample["lidar_bev"], rtol=0, atol=3e-4)
        torch.testing.assert_close(from_navsim["ego_status"], from_sample["ego_status"], rtol=0, atol=1e-5)
    # a camera at twice the resolution: resized, its intrinsics halved
    larger = navsim_data.features_from_agent_input(fake_agent_input(samples[0], scale=2), settings)
    original = navsim_data.features_from_sample(samples[0], settings)
    torch.testing.assert_close(larger["intrinsics"], original["intrinsics"], rtol=0, atol=1e-5)
    assert (larger["images"].float() - torch.from_numpy(np.array(samples[0].images)).float()).abs().mean() < 8.0
    assert navsim_data.navsim_command(np.array([0, 0, 0, 1])) == GO_STRAIGHT  # "unknown"
    with pytest.raises(ValueError, match="sensor config must load it"):
        empty = fake_agent_input(samples[0])
        empty.lidars[-1].lidar_pc = None
        navsim_data.features_from_agent_input(empty, settings)


def test_targets_and_the_loss_equal_our_training_module(samples):
    torch.manual_seed(0)
    config = small_config()
    agent = navsim_agent.AgentCore(config, training=True)
    settings = agent.settings
    future = types.SimpleNamespace(poses=samples[0].gt_trajectory)
    scene = types.SimpleNamespace(get_future_trajectory=lambda n: future if n == 8 else None)
    for key, value in navsim_data.targets_from_scene(scene, settings).items():
        torch.testing.assert_close(value, navsim_data.targets_from_sample(samples[0], settings)[key])
    features = {key: torch.stack([navsim_data.features_from_sample(s, settings)[key] for s in samples])
                for key in ("images", "intrinsics", "extrinsics", "ego_status", "command", "lidar_bev")}
    targets = {key: torch.stack([navsim_data.targets_from_sample(s, settings)[key] for s in samples])
               for key in ("trajectory", "trajectory_mask")}
    loss = agent.compute_loss(features, targets, agent(features))
    expected = agent.module._losses(collate(samples))[1]["loss"]
    torch.testing.assert_close(loss, expected, rtol=1e-6, atol=1e-6)
    loss.backward()
    assert agent.planner.encoder.lidar.projection.weight.grad.abs().sum() > 0
    optimiser = agent.get_optimizers()
    assert isinstance(optimiser, torch.optim.AdamW) and optimiser.defaults["lr"] == 1e-4
    assert optimiser.defaults["weight_decay"] == 0.0  # Adam 1e-4


@pytest.mark.parametrize("switch", ["refine", "pdm_head"])
def test_training_with_a_stage_after_the_steps_is_refused_since_the_devkit_does_not_run_it(switch):
    with pytest.raises(UserError, match=f"model.{switch}.*devkit"):
        navsim_agent.AgentCore(small_config(f"model.{switch}=true"), training=True)


def test_dynflowdrive_agent_trains_with_its_world_model(samples):
    torch.manual_seed(0)
    config = compose_config(["experiment=navsim_dynflowdrive", *SMALL, "world_model.vae_path=", "world_model.width=32",
                                                               "world_model.feedforward=64", "world_model.heads=2",
                                                               "world_model.layers=1"])
    agent = navsim_agent.AgentCore(config, training=True)
    assert agent.settings.delta == 3
    features = {key: torch.stack([navsim_data.features_from_sample(s, agent.settings)[key] for s in samples])
                for key in ("images", "intrinsics", "extrinsics", "ego_status", "command", "lidar_bev")}
    targets = {key: torch.stack([navsim_data.targets_from_sample(s, agent.settings)[key] for s in samples])
               for key in ("trajectory", "trajectory_mask", "next_images", "next_valid")}
    assert targets["next_valid"].any()
    loss = agent.compute_loss(features, targets, agent(features))
    loss.backward()
    assert torch.isfinite(loss) and agent.module.world_model is not None
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.module.world_model.parameters())


def test_agent_loads_our_checkpoint_and_its_navsim_training_checkpoint(samples, tmp_path):
    torch.manual_seed(0)
    config = small_config()
    trained = navsim_agent.AgentCore(config, training=True).eval()
    features = {key: torch.stack([navsim_data.features_from_sample(s, trained.settings)[key] for s in samples])
                for key in ("images", "intrinsics", "extrinsics", "ego_status", "command", "lidar_bev")}
    with torch.no_grad():
        expected = trained(features)["trajectory"]
    weights = save_checkpoint(tmp_path / "planner", trained.planner, config)
    ours = navsim_agent.AgentCore(checkpoint_path=str(weights)).eval()  # the config comes from the sidecar
    ours.initialize()
    navsim_ckpt = tmp_path / "navsim.ckpt"  # NavSim's Lightning module holds the agent as "agent"
    torch.save({"state_dict": {f"agent.{k}": v for k, v in trained.state_dict().items()}}, navsim_ckpt)
    evaluation = navsim_agent.AgentCore(config, checkpoint_path=str(navsim_ckpt)).eval()
    evaluation.initialize()
    with torch.no_grad():
        for agent in (ours, evaluation):
            torch.testing.assert_close(agent(features)["trajectory"], expected, rtol=0, atol=0)
    with pytest.raises(ValueError, match="data.num_future must be 8"):
        navsim_agent.AgentCore(small_config("data.num_future=6"))


def test_agent_without_navsim_says_what_is_missing():
    if navsim_agent.NAVSIM_IMPORT_ERROR is None:
        pytest.skip("navsim is installed")
    for cls in (navsim_agent.DynFlowDriveAgent, navsim_agent.DynFlowDriveFeatureBuilder):
        with pytest.raises(ModuleNotFoundError, match="package 'navsim'"):
            cls("experiment=navsim")
    with pytest.raises(ModuleNotFoundError, match="package 'navsim'"):
        navsim_agent.AgentCore(small_config()).get_sensor_config()


def test_the_devkit_agent_plans_on_real_data_and_checks_its_config(fake_navsim):
    with pytest.raises(ConfigError, match="model.backbone_weights is 'none': on real NavSim data the small_cnn"):
        fake_navsim.DynFlowDriveAgent(small_config())


# A stand-in of the devkit's agent interface (navsim v1.1: abstract_agent, dataclasses, feature builders).
class _AbstractAgent(torch.nn.Module, ABC):
    def __init__(self, requires_scene: bool = False):
        super().__init__()
        self.requires_scene = requires_scene

    @abstractmethod
    def name(self) -> str: ...

    @abstractmethod
    def get_sensor_config(self): ...

    @abstractmethod
    def initialize(self) -> None: ...

    def compute_trajectory(self, agent_input):  # what the devkit's default does
        self.eval()
        features = {}
        for builder in self.get_feature_builders():
            features.update(builder.compute_features(agent_input))
        features = {k: v.unsqueeze(0) for k, v in features.items()}
        with torch.no_grad():
            return self.forward(features)["trajectory"].squeeze(0).numpy()


@dataclass
class _SensorConfig:
    cam_f0: object
    cam_l0: object
    cam_l1: object
    cam_l2: object
    cam_r0: object
    cam_r1: object
    cam_r2: object
    cam_b0: object
    lidar_pc: object


class _Builder(ABC):
    @abstractmethod
    def get_unique_name(self) -> str: ...


@pytest.fixture
def fake_navsim(monkeypatch):
    modules = {name: types.ModuleType(name) for name in (
        "navsim", "navsim.agents", "navsim.agents.abstract_agent", "navsim.common", "navsim.common.dataclasses",
        "navsim.planning", "navsim.planning.training", "navsim.planning.training.abstract_feature_target_builder")}
    modules["navsim.agents.abstract_agent"].AbstractAgent = _AbstractAgent
    modules["navsim.common.dataclasses"].SensorConfig = _SensorConfig
    builders = modules["navsim.planning.training.abstract_feature_target_builder"]
    builders.AbstractFeatureBuilder = type("AbstractFeatureBuilder", (_Builder,), {})
    builders.AbstractTargetBuilder = type("AbstractTargetBuilder", (_Builder,), {})
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    yield importlib.reload(navsim_agent)
    monkeypatch.undo()
    importlib.reload(navsim_agent)


def test_agent_implements_the_navsim_interface(fake_navsim, samples):
    torch.manual_seed(0)
    agent = fake_navsim.DynFlowDriveAgent(small_config("allow_untrained=true"))  # the small CNN of random weights
    assert isinstance(agent, _AbstractAgent) and agent.name() == "DynFlowDriveAgent"
    sensors = agent.get_sensor_config()
    assert (sensors.cam_f0, sensors.cam_r0, sensors.cam_l0, sensors.lidar_pc) == ([3], [3], [3], [3])
    assert not any((sensors.cam_l1, sensors.cam_l2, sensors.cam_r1, sensors.cam_r2, sensors.cam_b0))
    [feature_builder], [target_builder] = agent.get_feature_builders(), agent.get_target_builders()
    assert isinstance(feature_builder, sys.modules[
        "navsim.planning.training.abstract_feature_target_builder"].AbstractFeatureBuilder)
    assert target_builder.get_unique_name() == "dynflowdrive_target"
    poses = agent.compute_trajectory(fake_agent_input(samples[0]))
    assert poses.shape == (8, 3) and np.isfinite(poses).all()
    with torch.no_grad():
        expected = agent.planner.forward_batch(collate(samples[:1])).best_trajectory[0].numpy()
    np.testing.assert_allclose(poses, expected, atol=1e-5)
    history = fake_navsim.DynFlowDriveAgent(small_config("model.history=true", "data.history=true",
                                                         "allow_untrained=true"))
    assert history.get_sensor_config().cam_l0 == [2, 3]  # and t - 0.5 s for prev_images


# ---------------------------------------------------------------------------------------- real NavSim data
REAL = ["experiment=navsim_dynflowdrive", "model.num_modes=4", *SMALL[2:], "world_model.width=32",
        "world_model.feedforward=64", "world_model.heads=2", "world_model.layers=1", "vae.block_out_channels=[8,16]",
        "vae.norm_num_groups=8"]  # the NavSim DynFlowDrive config with its k-means anchors, small


def test_on_real_navsim_data_the_agent_refuses_random_weights_and_the_synthetic_worlds_vae_and_anchors(
        navsim_world, default_subset, tmp_path, monkeypatch, capsys):
    """docs/navsim.md's anchors and pretrain-vae commands (shrunk) make what experiment=navsim_dynflowdrive points
    at; the agent on real data refuses each, naming the field, and builds once all are NavSim's or said."""
    from dynflowdrive.model.anchors import save_anchors
    from dynflowdrive.model.world_features import build_small_vae
    from tests.documented import documented_commands, shrunk

    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "navsim").symlink_to(navsim_world)
    commands = {words[0]: words for words in documented_commands("navsim.md")}
    # 4 global anchors of the default world's longer scenes (the 4 s NavSim-form scenes have no full 8-pose future)
    assert main(shrunk(commands["anchors"], {}, {"--modes": "4", "--data": str(default_subset)})) == 0
    assert main(shrunk(commands["pretrain-vae"], {"pretrain-vae": ["vae.steps=2", *REAL[-2:]]})) == 0
    capsys.readouterr()

    def refused(*extra: str, training: bool = True) -> str:
        with pytest.raises(ConfigError) as error:
            navsim_agent.AgentCore(compose_config([*REAL, *extra]), training=training, real_data=True)
        return str(error.value)

    assert refused() == ("model.backbone_weights is 'none': on real NavSim data the small_cnn backbone would train "
                         "from random weights; name a local ImageNet state dict (.pth / .safetensors), or "
                         "allow_untrained=true to start from random weights on purpose")
    assert refused("allow_untrained=true") == (
        "world_model.vae_path runs/navsim_vae: a VAE that `dynflowdrive pretrain-vae` trained on the synthetic world "
        "(data/navsim); on real NavSim data name a pretrained AutoencoderKL (e.g. an SD VAE)")
    build_small_vae(compose_config(REAL).vae, seed=0).save_pretrained(tmp_path / "sd_vae")  # a stand-in's layout
    assert refused("allow_untrained=true", "world_model.vae_path=sd_vae") == (
        f"model.anchors_path runs/navsim_anchors256.safetensors: k-means anchors of the synthetic world "
        f"({default_subset}); on real NavSim data cluster NavSim's own train trajectories "
        "(dynflowdrive.model.anchors.compute_anchors, save_anchors) or set model.anchors=learned")
    assert refused("allow_untrained=true", "world_model.vae_path=", training=False).startswith("model.anchors_path")
    rng = np.random.default_rng(0)
    trajectories = np.stack([arc(k, 8.0, 8) for k in rng.uniform(-0.04, 0.04, 40)])
    save_anchors("navtrain_anchors.safetensors", compute_anchors(trajectories, rng.integers(0, 3, 40), 4,
                                                                 per_command=False, seed=0), {"source": "navtrain"})
    agent = navsim_agent.AgentCore(compose_config([*REAL, "allow_untrained=true", "world_model.vae_path=sd_vae",
                                                   "model.anchors_path=navtrain_anchors.safetensors"]),
                                   training=True, real_data=True)
    assert agent.module.world_model is not None and agent.planner.decoder.anchor_units.shape == (3, 4, 8, 3)
    planning = navsim_agent.AgentCore(compose_config([*REAL, "allow_untrained=true", "world_model.vae_path=",
                                                      "model.anchors=learned"]), real_data=True)
    assert planning.module is None  # planning reads no VAE
    synthetic = navsim_agent.AgentCore(compose_config(REAL), training=True)  # the synthetic world: as configured
    assert synthetic.config.world_model.vae_path == "runs/navsim_vae"


class Payload:
    """Unpickling this creates ``marker``: any code could run there instead."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (self.marker,))


def test_agent_reads_a_lightning_ckpt_with_the_restricted_unpickler_and_refuses_other_objects(samples, tmp_path):
    import lightning.pytorch as pl

    torch.manual_seed(0)
    config = small_config()
    agent = navsim_agent.AgentCore(config, training=True)
    keys = ("images", "intrinsics", "extrinsics", "ego_status", "command", "lidar_bev")
    features = {key: torch.stack([navsim_data.features_from_sample(s, agent.settings)[key] for s in samples])
                for key in keys}
    targets = {key: torch.stack([navsim_data.targets_from_sample(s, agent.settings)[key] for s in samples])
               for key in ("trajectory", "trajectory_mask")}

    class AgentLightningModule(pl.LightningModule):  # as the devkit's trainer holds the agent: "agent."
        def __init__(self, agent):
            super().__init__()
            self.agent = agent

        def training_step(self, batch, _):
            return self.agent.compute_loss(batch[0], batch[1], self.agent(batch[0]))

        def configure_optimizers(self):
            return self.agent.get_optimizers()

    loader = torch.utils.data.DataLoader([(features, targets)], batch_size=None)
    trainer = pl.Trainer(max_steps=1, accelerator="cpu", logger=False, enable_progress_bar=False,
                         enable_model_summary=False, default_root_dir=tmp_path,
                         callbacks=[pl.callbacks.ModelCheckpoint(dirpath=tmp_path, filename="epoch")])
    trainer.fit(AgentLightningModule(agent), loader)
    assert set(torch.load(tmp_path / "epoch.ckpt", weights_only=True)) >= {"state_dict", "optimizer_states", "loops"}
    evaluation = navsim_agent.AgentCore(config, checkpoint_path=str(tmp_path / "epoch.ckpt")).eval()
    evaluation.initialize()
    with torch.no_grad():
        torch.testing.assert_close(evaluation(features)["trajectory"], agent.eval()(features)["trajectory"],
                                   rtol=0, atol=0)
    marker = tmp_path / "ran"
    torch.save({"state_dict": {}, "hyper_parameters": Payload(marker)}, tmp_path / "evil.ckpt")
    with pytest.raises(UserError, match="evil.ckpt: refused, the pickle holds more than tensors and plain data"):
        navsim_agent.AgentCore(config, checkpoint_path=str(tmp_path / "evil.ckpt")).initialize()
    assert not marker.exists()
