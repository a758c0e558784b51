"""The grasp map G*prob: a GG-CNN in Flax on hand-eye depth, and the paper's post-processing.

GG-CNN (Generative Grasping CNN, Morrison, Corke and Leitner, RSS 2018; IJRR 2020) is a
small fully convolutional network that maps a depth image to four images of the same size:
grasp quality (how good a grasp centred on that pixel is, in [0, 1]), the grasp angle as
cos(2 theta) and sin(2 theta) (a parallel-jaw grasp is symmetric under a half turn), and the
jaw opening. Its published network takes 300 x 300 crops: convolutions of 9, 5, 3 pixels with
strides 3, 2, 2 (32, 16, 8 filters), the same back up with transposed convolutions, and one
2 x 2 head per output. Here the hand-eye image is 64 x 64 (`envs.cameras.HAND_CAMERA`), so
the strides are 2, 2, 2 (64 -> 8 -> 64) and the kernels 5, 3, 3: the same three-level shape
at the smaller size; the heads are 3 x 3 convolutions. The way back up is a nearest-neighbour
upsampling by the stride followed by a convolution of the level's size, not a transposed
convolution: the same receptive fields and output sizes, without transposed convolutions'
checkerboard pattern (Odena, Dumoulin and Olah, "Deconvolution and checkerboard artifacts",
Distill 2016), and its gradient ran 5 times faster on this repository's CPU (0.83 against 4.2
s a step at 32 images). The input is the depth image minus its mean, clipped to +-1 m, as
GG-CNN centres its depth crops.

The paper's post-processing (its section on gripper-agnostic grasping knowledge), exactly:
discard the pixels whose quality is below 0.7, take the centroid of the others, and set
G*prob to 1 on the disc of radius 30 pixels about it (0 elsewhere). The radius is in the
pixels of GG-CNN's 300-pixel input; at this camera's 64 pixels it scales to 30 * 64 / 300 =
6.4 pixels (`GraspMapConfig.radius_px`). An image with no pixel above the threshold has an
empty map (``found`` False).

How the map reaches the policy (`point_mask`): every point of the scene camera's cloud is
projected into the hand-eye image taken at the same step, and it gets a fourth channel, 1 if
it falls in the G*prob disc (and in front of the camera), else 0. So the policy's points say
which of them lie where a grasp is predicted, whatever gripper is mounted: the map comes from
the object's depth alone, and the network never saw gripper pixels labelled as graspable.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dpadapt_jax.files import json_lists, tuple_fields
from envs.cameras import HAND_CAMERA, CameraSpec, camera_pose, pixel_directions, render_depth
from envs.checks import check_range

GGCNN_INPUT_PX = 300  # GG-CNN's published input size (pixels a side)
PAPER_RADIUS_PX = 30.0  # the paper's G*prob disc, in GG-CNN's input pixels
PAPER_THRESHOLD = 0.7  # the paper's quality threshold
MAX_WIDTH = 0.1  # m: the width head predicts opening / MAX_WIDTH
DEPTH_CLIP = 1.0  # m: the centred depth is clipped to +- this


def paper_radius(camera: CameraSpec) -> float:
    """The paper's 30-pixel disc scaled from GG-CNN's 300-pixel input to ``camera``'s size."""
    return PAPER_RADIUS_PX * min(camera.width, camera.height) / GGCNN_INPUT_PX


@dataclasses.dataclass(frozen=True, kw_only=True)
class GraspMapConfig:
    """The hand-eye camera, GG-CNN's sizes and the post-processing (frozen, validated).

    Attributes:
      camera: the hand-eye depth camera (its width and height must divide by 2^levels).
      features: filters per level, encoder order (GG-CNN: 32, 16, 8).
      kernels: kernel size per level; strides: stride per level.
      threshold: quality below which pixels are discarded (the paper's 0.7).
      radius_px: the G*prob disc's radius in this camera's pixels (the paper's 30 px of a
        300-px input, scaled: `paper_radius`).
    """

    camera: CameraSpec = HAND_CAMERA
    features: tuple[int, ...] = (32, 16, 8)
    kernels: tuple[int, ...] = (5, 3, 3)
    strides: tuple[int, ...] = (2, 2, 2)
    threshold: float = PAPER_THRESHOLD
    radius_px: float = paper_radius(HAND_CAMERA)

    def __post_init__(self):
        if not isinstance(self.camera, CameraSpec):
            raise ValueError(f"camera={self.camera!r} is out of range: allowed a CameraSpec")
        for name in ("features", "kernels", "strides"):
            value = getattr(self, name)
            ok = isinstance(value, tuple) and len(value) == len(self.features) >= 1
            ok = ok and all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value
            )
            if not ok:
                raise ValueError(
                    f"{name}={value!r} is out of range: allowed a tuple of positive integers, "
                    f"one per level ({len(self.features)})"
                )
        scale = math.prod(self.strides)
        for side in ("width", "height"):
            size = getattr(self.camera, side)
            if size % scale:
                raise ValueError(
                    f"camera.{side}={size} is out of range: allowed multiples of {scale} "
                    f"(the product of strides {self.strides})"
                )
        check_range("threshold", self.threshold, 0.0, 1.0, low_open=True, high_open=True)
        check_range(
            "radius_px",
            self.radius_px,
            0.0,
            float(max(self.camera.width, self.camera.height)),
            low_open=True,
        )

    def replace(self, **changes: Any) -> GraspMapConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples become lists)."""
        return json_lists(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> GraspMapConfig:
        data = dict(data)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"GraspMapConfig: unknown fields {unknown}; known: {sorted(names)}")
        try:
            if "camera" in data:
                data["camera"] = CameraSpec(**tuple_fields(data["camera"]))
            return cls(**tuple_fields(data))
        except TypeError as err:
            raise ValueError(f"GraspMapConfig: {err}") from None


class GGCNN(nn.Module):
    """Depth [..., H, W] (m) -> dict of quality, cos2, sin2, width, each [..., H, W]."""

    features: Sequence[int] = (32, 16, 8)
    kernels: Sequence[int] = (5, 3, 3)
    strides: Sequence[int] = (2, 2, 2)

    @nn.compact
    def __call__(self, depth: jax.Array) -> dict[str, jax.Array]:
        lead = depth.shape[:-2]
        x = preprocess(depth).reshape(-1, *depth.shape[-2:], 1)
        for f, k, s in zip(self.features, self.kernels, self.strides, strict=True):
            x = nn.relu(nn.Conv(f, (k, k), strides=(s, s), padding="SAME")(x))
        for f, k, s in reversed(list(zip(self.features, self.kernels, self.strides, strict=True))):
            b, h, w, c = x.shape
            x = jax.image.resize(x, (b, h * s, w * s, c), "nearest")
            x = nn.relu(nn.Conv(f, (k, k), padding="SAME")(x))
        out = {}
        for name in ("quality", "cos2", "sin2", "width"):
            head = nn.Conv(1, (3, 3), padding="SAME", name=f"head_{name}")(x)[..., 0]
            out[name] = head.reshape(*lead, *head.shape[-2:])
        return out


def preprocess(depth: jax.Array) -> jax.Array:
    """GG-CNN's input: the depth minus its mean over the image, clipped to +-`DEPTH_CLIP`."""
    mean = jnp.mean(depth, axis=(-2, -1), keepdims=True)
    return jnp.clip(depth - mean, -DEPTH_CLIP, DEPTH_CLIP)


def make_ggcnn(config: GraspMapConfig) -> GGCNN:
    return GGCNN(features=config.features, kernels=config.kernels, strides=config.strides)


def init_ggcnn(config: GraspMapConfig, key: jax.Array) -> Any:
    cam = config.camera
    return make_ggcnn(config).init(key, jnp.zeros((1, cam.height, cam.width), jnp.float32))


def ggcnn_loss(
    outputs: Mapping[str, jax.Array], labels: Mapping[str, jax.Array], positive_weight: float
) -> jax.Array:
    """Mean squared error of the four heads, per pixel, as GG-CNN trains.

    Labels: quality {0, 1}, and cos2 / sin2 / width where quality is 1 (0 elsewhere, as in
    GG-CNN's label images). Grasp pixels are rare (about 1% of a hand-eye image), so every
    pixel's error is weighted by ``1 + positive_weight * quality label``: unweighted, a map
    of zeros is a near-optimum that no pixel clears the 0.7 threshold from.
    """
    w = 1.0 + positive_weight * labels["quality"]
    total = 0.0
    for name in ("quality", "cos2", "sin2", "width"):
        total = total + jnp.sum(w * (outputs[name] - labels[name]) ** 2) / jnp.sum(w)
    return total


def grasp_map(quality: jax.Array, threshold: float, radius_px: float):
    """The paper's G*prob of one quality image [H, W]: (map [H, W] float32 in {0, 1},
    centroid [2] (row, col), found [] bool). Pixels >= ``threshold`` are kept; their centroid
    is the disc's centre; no kept pixel gives an empty map (centroid at the image centre)."""
    h, w = quality.shape
    rows, cols = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij"
    )
    keep = quality >= threshold
    count = jnp.sum(keep)
    found = count > 0
    safe = jnp.maximum(count, 1).astype(jnp.float32)
    centroid = jnp.where(
        found,
        jnp.stack([jnp.sum(rows * keep) / safe, jnp.sum(cols * keep) / safe]),
        jnp.array([(h - 1) / 2, (w - 1) / 2], jnp.float32),
    )
    dist2 = (rows - centroid[0]) ** 2 + (cols - centroid[1]) ** 2
    disc = (dist2 <= radius_px**2) & found
    return disc.astype(jnp.float32), centroid, found


def project_points(camera: CameraSpec, points: jax.Array, cam_pos: jax.Array, cam_xmat: jax.Array):
    """World points [N, 3] -> (row, col) [N, 2] in ``camera``'s image (pixel-centre units, as
    `pixel_directions` lays them out) and in_front [N] bool (ahead of the camera)."""
    local = (points - cam_pos) @ cam_xmat  # camera frame: x right, y up, -z forward
    ahead = -local[:, 2]
    in_front = ahead > 1e-6
    safe = jnp.where(in_front, ahead, 1.0)
    half_h = math.tan(math.radians(camera.fovy) / 2)
    half_w = half_h * camera.width / camera.height
    x = local[:, 0] / safe / half_w  # in [-1, 1] across the image
    y = local[:, 1] / safe / half_h
    col = (x + 1) / 2 * camera.width - 0.5
    row = (1 - y) / 2 * camera.height - 0.5
    return jnp.stack([row, col], axis=-1), in_front


def point_mask(
    config: GraspMapConfig,
    points: jax.Array,
    cam_pos: jax.Array,
    cam_xmat: jax.Array,
    centroid: jax.Array,
    found: jax.Array,
) -> jax.Array:
    """[N] float32: 1 for the points whose projection into the hand-eye image lies in the
    G*prob disc about ``centroid`` (and in front of the camera), 0 for the others."""
    pix, in_front = project_points(config.camera, points, cam_pos, cam_xmat)
    dist2 = jnp.sum((pix - centroid) ** 2, axis=-1)
    return ((dist2 <= config.radius_px**2) & in_front & found).astype(jnp.float32)


def pixel_to_world(camera: CameraSpec, depth: jax.Array, pixel: jax.Array, cam_pos, cam_xmat):
    """The world point [3] seen at (row, col) ``pixel`` (rounded to the nearest pixel) of a
    depth image [H, W]: the inverse of `project_points` at that pixel's depth."""
    row = jnp.clip(jnp.round(pixel[0]).astype(jnp.int32), 0, camera.height - 1)
    col = jnp.clip(jnp.round(pixel[1]).astype(jnp.int32), 0, camera.width - 1)
    ray = jnp.asarray(pixel_directions(camera), depth.dtype)[row, col]
    local = ray * (depth[row, col] / -ray[2])
    return cam_pos + cam_xmat @ local


def predict(config: GraspMapConfig, params: Any, depth: jax.Array) -> dict[str, jax.Array]:
    """GG-CNN's four images of depth [..., H, W] (quality, cos2, sin2, width)."""
    return make_ggcnn(config).apply(params, depth)


def hand_view_map(config: GraspMapConfig, params: Any, m, d):
    """The hand-eye view of ``d`` and its G*prob: (depth [H, W], camera position [3], camera
    axes [3, 3], centroid [2], found []). ``d`` holds the kinematics."""
    depth = render_depth(config.camera, m, d)
    cam_pos, cam_xmat = camera_pose(config.camera, m, d)
    quality = predict(config, params, depth)["quality"]
    _, centroid, found = grasp_map(quality, config.threshold, config.radius_px)
    return depth, cam_pos, cam_xmat, centroid, found


# ---------------------------------------------------------------------------------------
# Files: weights (flax msgpack) and a JSON card (config, training record, the weights' hash)

WEIGHTS_FILE = "ggcnn.msgpack"
CARD_FILE = "ggcnn.json"


def save(out_dir, config: GraspMapConfig, params: Any, record: Mapping[str, Any]) -> None:
    """Writes ``out_dir/ggcnn.msgpack`` and ``out_dir/ggcnn.json`` (atomically, weights first;
    the card holds the weights' sha256, so a torn or altered pair is refused by `load`)."""
    import hashlib
    from pathlib import Path

    from flax import serialization

    from dpadapt_jax.files import write_atomic, write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    blob = serialization.to_bytes(jax.device_get(params))
    write_atomic(out / WEIGHTS_FILE, blob)
    card = {
        "config": config.to_dict(),
        "sha256": hashlib.sha256(blob).hexdigest(),
        **dict(record),
    }
    write_json(out / CARD_FILE, card)


def load(path) -> tuple[GraspMapConfig, Any, dict[str, Any]]:
    """(config, params, card) of a directory `save` wrote; a one-line ValueError names what
    is missing, altered or of the wrong shape."""
    import hashlib
    import json
    from pathlib import Path

    from flax import serialization

    from dpadapt_jax.files import portable_path

    path = Path(path)
    card_path, weights_path = path / CARD_FILE, path / WEIGHTS_FILE
    for p in (card_path, weights_path):
        if not p.is_file():
            raise ValueError(f"{portable_path(path)} is not a GG-CNN directory: no {p.name}")
    try:
        card = json.loads(card_path.read_text())
        config = GraspMapConfig.from_dict(card["config"])
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{portable_path(card_path)} is not a GG-CNN card: {err}") from None
    blob = weights_path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != card.get("sha256"):
        raise ValueError(f"{portable_path(weights_path)} does not match the sha256 in its card")
    target = jax.eval_shape(lambda: init_ggcnn(config, jax.random.key(0)))
    target = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), target)
    try:
        params = serialization.from_bytes(target, blob)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{portable_path(weights_path)} does not fit its config: {err}") from None
    for a, b in zip(
        jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(target), strict=True
    ):
        if a.shape != b.shape:
            raise ValueError(
                f"{portable_path(weights_path)}: a weight of shape {a.shape}, "
                f"its config wants {b.shape}"
            )
    return config, params, card
