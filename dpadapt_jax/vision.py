"""What a point-cloud policy sees: its camera, its cloud and its encoder, as one config.

A `VisionConfig` names the camera (`envs.cameras.CameraSpec`: mount, pose, field of view,
resolution, depth range), the cloud made from the camera's depth image
(`dpadapt_jax.pointcloud.PointCloudSpec`: the workspace box it is cropped to, the point
count and the sampler) and the sizes of DP3's encoder (`dpadapt_jax.dp3`). It lives in the
policy's config (``PolicyConfig.vision``) and so in its checkpoint, so a policy is always
shown the frames it was trained on.

Frames are rendered from MuJoCo states, never stored: `frames_from_qpos` puts positions
into a data, runs the kinematics and renders, which is what training does for every step of
a dataset (`dataset_clouds`, from ``states.npz``) and what the rollout does at each chunk
boundary for the To frames the policy reads (the positions of those steps are kept in the
unroll's history). The same function on both sides: the policy sees in closed loop what it
saw in training, except for what the new gripper changes in the picture.

With a grasp map (``VisionConfig.grasp_map``, `dpadapt_jax.ggcnn`) the same frame also renders
the hand-eye camera, runs the policy's GG-CNN on it, and marks each point of the cloud that
projects into the G*prob disc: the points get a fourth channel.

The robot state a vision policy reads is the leading ``state_size`` entries of the
observation (flange position, tool rotation, jaw opening: ``envs.tasks.layout``); the object
pose and the task target are not read: the policy sees the scene instead.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from dpadapt_jax import pointcloud as pc
from dpadapt_jax.files import json_lists, tuple_fields
from dpadapt_jax.ggcnn import GraspMapConfig, hand_view_map, point_mask
from envs.cameras import (
    SCENE_CAMERA,
    CameraSpec,
    camera_pose,
    depth_to_points,
    geoms_of_bodies,
    render_depth_and_geom,
)
from envs.checks import check_range
from envs.robots import ARM_BODIES

# Flange position (3) + tool rotation 6-D (6) + jaw opening (1): the observation's robot part.
ROBOT_STATE_SIZE = 10
# The workspace the clouds are cropped to (m, world frame). The table plane (z = 0) is cut
# away just above its surface, as DP3 crops the table, so points fall on what stands on it:
# objects, platform, cup, the fingers and the arm's lower links.
WORKSPACE_LO = (0.15, -0.40, 0.003)
WORKSPACE_HI = (0.85, 0.40, 0.50)
DEFAULT_CLOUD = pc.PointCloudSpec(
    n_points=512, sampler="fps", box_lo=WORKSPACE_LO, box_hi=WORKSPACE_HI
)


def _check_dims(name: str, value: Any) -> None:
    ok = isinstance(value, tuple) and len(value) >= 1
    ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value)
    if not ok:
        raise ValueError(f"{name}={value!r} is out of range: allowed a tuple of positive integers")


@dataclasses.dataclass(frozen=True, kw_only=True)
class VisionConfig:
    """Camera, cloud and encoder of a point-cloud policy (frozen, hashable, validated).

    Attributes:
      camera: the camera whose depth image makes the cloud.
      cloud: crop box, point count (at most the camera's pixels) and sampler.
      point_channels: DP3's per-point MLP widths; point_out_dim: the cloud feature size.
      state_mlp_dims: the robot-state MLP widths (its last is the state feature size).
      state_size: how many leading observation entries are the robot state.
      grasp_map: the hand-eye G*prob (`dpadapt_jax.ggcnn.GraspMapConfig`), or None. With
        one, every point gets a fourth channel: 1 where it projects into the step's G*prob
        disc, else 0 (the paper's O* = G*prob x scene x adapted state; its GG-CNN weights are
        the policy's ``params["grasp"]``, frozen in training).
      mask_arm: take the arm's own links (`envs.robots.ARM_BODIES`) out of the cloud: a
        pixel whose ray first hits one of them counts as no return, as a robot mask from the
        arm's known kinematics would make it. What stays is the scene, the gripper and what
        the links do not hide. Off by default: the camera sees everything, as in DP3.
    """

    camera: CameraSpec = SCENE_CAMERA
    cloud: pc.PointCloudSpec = DEFAULT_CLOUD
    point_channels: tuple[int, ...] = (64, 128, 256)
    point_out_dim: int = 64
    state_mlp_dims: tuple[int, ...] = (64, 64)
    state_size: int = ROBOT_STATE_SIZE
    grasp_map: GraspMapConfig | None = None
    mask_arm: bool = False

    def __post_init__(self):
        if not isinstance(self.mask_arm, bool):
            raise ValueError(f"mask_arm={self.mask_arm!r} is out of range: allowed true or false")
        if not isinstance(self.camera, CameraSpec):
            raise ValueError(f"camera={self.camera!r} is out of range: allowed a CameraSpec")
        if self.grasp_map is not None and not isinstance(self.grasp_map, GraspMapConfig):
            raise ValueError(
                f"grasp_map={self.grasp_map!r} is out of range: allowed a GraspMapConfig or None"
            )
        if not isinstance(self.cloud, pc.PointCloudSpec):
            raise ValueError(f"cloud={self.cloud!r} is out of range: allowed a PointCloudSpec")
        pixels = self.camera.width * self.camera.height
        check_range(
            "cloud.n_points",
            self.cloud.n_points,
            1,
            pixels,
            integer=True,
            rule=f"at most the camera's {self.camera.width} x {self.camera.height} pixels",
        )
        _check_dims("point_channels", self.point_channels)
        _check_dims("state_mlp_dims", self.state_mlp_dims)
        check_range("point_out_dim", self.point_out_dim, 1, None, integer=True)
        check_range("state_size", self.state_size, 1, None, integer=True)

    @property
    def point_dim(self) -> int:
        """Channels per point: x, y, z and, with a grasp map, the G*prob mask."""
        return 3 if self.grasp_map is None else 4

    def normalize_points(self, points: jax.Array) -> jax.Array:
        """World-frame points [..., C] -> [-1, 1]^3 over the crop box in x, y, z (a fixed map,
        as the policy normalizes its other inputs to [-1, 1]; nothing to fit); a mask
        channel stays as it is."""
        lo, hi = np.asarray(self.cloud.box_lo), np.asarray(self.cloud.box_hi)
        xyz = ((points[..., :3] - (lo + hi) / 2) / ((hi - lo) / 2)).astype(points.dtype)
        return jnp.concatenate([xyz, points[..., 3:]], axis=-1)

    @property
    def frame_feature_dim(self) -> int:
        """Features of one observation frame: cloud feature + robot-state feature."""
        return self.point_out_dim + self.state_mlp_dims[-1]

    def replace(self, **changes: Any) -> VisionConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples become lists; no ``grasp_map`` key when there is none and no
        ``mask_arm`` key when it is off, so the configs of policies without them read as they
        always did)."""
        out = json_lists(dataclasses.asdict(self))
        if self.grasp_map is None:
            del out["grasp_map"]
        if not self.mask_arm:
            del out["mask_arm"]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> VisionConfig:
        """Inverse of ``to_dict``; unknown or missing keys are a ``ValueError``."""
        data = dict(data)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"VisionConfig: unknown fields {unknown}; known: {sorted(names)}")
        try:
            if "camera" in data:
                data["camera"] = CameraSpec(**tuple_fields(data["camera"]))
            if "cloud" in data:
                data["cloud"] = pc.PointCloudSpec(**tuple_fields(data["cloud"]))
            if data.get("grasp_map") is not None:
                data["grasp_map"] = GraspMapConfig.from_dict(data["grasp_map"])
            return cls(**tuple_fields(data))
        except TypeError as err:
            raise ValueError(f"VisionConfig: {err}") from None


def dataset_scene(meta: Mapping[str, Any]):
    """The task environment a dataset was collected in (`envs.load` of the task, robot,
    gripper and task config that its ``meta.json`` records)."""
    from envs import load
    from envs.tasks import config_from_json

    config = config_from_json(meta["task"], meta["config"])
    return load(meta["task"], robot=meta["robot"], gripper=meta["gripper"], config=config)


def check_dataset_view(camera: CameraSpec, dataset) -> float:
    """Refuses (one-line ValueError) a camera that sees none of the crop box in the first
    step of ``dataset`` (C MuJoCo, no compile); returns the fraction of pixels that do."""
    import mujoco

    from envs.cameras import check_sees_workspace
    from envs.scene import make_model
    from envs.tasks import config_from_json

    meta = dataset.meta
    config = config_from_json(meta["task"], meta["config"])
    m = make_model(meta["robot"], meta["gripper"], meta["task"], **config.scene_options())
    if dataset.qpos.shape[1] != m.nq:
        raise ValueError(
            f"the dataset's qpos has {dataset.qpos.shape[1]} entries, its scene {m.nq}"
        )
    d = mujoco.MjData(m)
    d.qpos[:] = dataset.qpos[0]
    mujoco.mj_forward(m, d)
    return check_sees_workspace(camera, m, d, WORKSPACE_LO, WORKSPACE_HI)


def render_frame(
    vision: VisionConfig, m: mjx.Model, d: mjx.Data, key: jax.Array, grasp_params: Any = None
) -> tuple[jax.Array, jax.Array]:
    """(cloud [N, point_dim] world frame, ok [N]) of the camera in ``d`` (kinematics done).

    With a grasp map, ``grasp_params`` are its GG-CNN's weights: the hand-eye view of ``d``
    gives G*prob, and each point's fourth channel says whether it projects into the disc.
    """
    pos, xmat = camera_pose(vision.camera, m, d)
    depth, geom = render_depth_and_geom(vision.camera, m, d)
    points, valid = depth_to_points(vision.camera, depth, pos, xmat)
    if vision.mask_arm:
        valid = valid & ~jnp.isin(geom.reshape(-1), geoms_of_bodies(m, ARM_BODIES))
    cloud, ok = pc.process(vision.cloud, points, valid, key)
    if vision.grasp_map is None:
        return cloud, ok
    if grasp_params is None:
        raise ValueError("a vision config with a grasp map needs its GG-CNN's grasp_params")
    _, cam_pos, cam_xmat, centroid, found = hand_view_map(vision.grasp_map, grasp_params, m, d)
    mask = point_mask(vision.grasp_map, cloud, cam_pos, cam_xmat, centroid, found)
    return jnp.concatenate([cloud, mask[:, None].astype(cloud.dtype)], axis=-1), ok


def frames_from_qpos(
    vision: VisionConfig,
    m: mjx.Model,
    d: mjx.Data,
    qpos: jax.Array,
    key: jax.Array,
    grasp_params: Any = None,
) -> tuple[jax.Array, jax.Array]:
    """Clouds [F, N, point_dim] and ok [F, N] of F MuJoCo positions [F, nq] in the scene of
    ``m`` (``grasp_params``: see `render_frame`).

    ``d`` supplies everything but the positions (any data of the model will do: rendering
    reads only the poses that the kinematics computes from ``qpos``).
    """
    keys = jax.random.split(key, qpos.shape[0])
    return jax.vmap(lambda q, k: _from_qpos(vision, m, d, q, k, grasp_params))(qpos, keys)


def dataset_clouds(
    vision: VisionConfig,
    m: mjx.Model,
    d: mjx.Data,
    qpos: np.ndarray,
    *,
    seed: int = 0,
    batch: int = 256,
    progress: bool = False,
    grasp_params: Any = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The clouds of every dataset step: float32 [N, n_points, point_dim] and bool
    [N, n_points] (``grasp_params``: see `render_frame`).

    Rendered in batches of ``batch`` steps by one compiled program; step i's sampling key is
    ``fold_in(PRNGKey(seed), i)`` (the random sampler; FPS ignores it), so the clouds do not
    depend on the batch size.
    """
    from tqdm import tqdm

    check_range("batch", batch, 1, None, integer=True)
    qpos = np.asarray(qpos, np.float32)
    steps = qpos.shape[0]
    base = jax.random.PRNGKey(seed)
    render = jax.jit(jax.vmap(lambda q, k, g: _from_qpos(vision, m, d, q, k, g), (0, 0, None)))
    clouds, oks = [], []
    for first in tqdm(range(0, steps, batch), desc="render clouds", disable=not progress):
        idx = np.minimum(np.arange(first, first + batch), steps - 1)  # pad the last batch
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(idx))
        cloud, ok = render(jnp.asarray(qpos[idx]), keys, grasp_params)
        n = min(batch, steps - first)
        clouds.append(np.asarray(cloud[:n]))
        oks.append(np.asarray(ok[:n]))
    return np.concatenate(clouds).astype(np.float32), np.concatenate(oks)


def _from_qpos(vision, m, d, q, key, grasp_params=None):
    dk = mjx.kinematics(m, d.replace(qpos=q))
    return render_frame(vision, m, dk, key, grasp_params)
