"""Mimir's live runtime as a NAVSIM agent: copy this one file into a NAVSIM checkout (docs/navsim.md).

`run_pdm_score` instantiates `MimirAgent`, calls `initialize()` once per worker, then `compute_trajectory(agent_input)`
per scene token. Each AgentInput becomes one `mimir.SensorFrame/1` message (the msgpack wire format of
schemas/messages.py: arrays as {dtype, shape, data}) published on `mimir/<ns>/sensors/frame` to a running
`mimir launch --profile navsim` stack (slow guidance + fast planner, no world) over zenoh on loopback; the
planner's `mimir.Plan/1` for that frame comes back on `mimir/<ns>/plan` and is returned as NAVSIM's Trajectory
(8 poses, 0.5 s apart, ego frame). Waits are bounded; a stack that is not up is a one-line RuntimeError.

Runs in NAVSIM's environment (Python 3.9, numpy 1.23, opencv 4.9) plus `eclipse-zenoh` and `msgpack`; it imports
none of Mimir's packages. NAVSIM's classes are imported when first needed, so this file also imports where
`navsim` is absent (Mimir's tests drive it with stand-ins through `use_navsim_api`).

The feature code (TransFuser's camera cut and stitch, the LiDAR histogram on the preset's BEV grid, the ego
status fields) is the one Mimir's OpenScene reader (`mimir data navsim`) uses, so training and serving agree.

Order of tokens: NAVSIM's run_pdm_score iterates over a set of tokens, so the scenes of a log arrive in no useful
order. The agent therefore keeps no state that depends on the previous call: each scene is keyed by (log,
timestamp) and served as its own episode, on the schedule the stack keeps on a car (guidance on every 2nd frame,
the goal cache extending it 0.5 s on the frames between): a scene at an even 0.5 s step gets fresh guidance on its
current frame; at an odd step the agent first sends the scene's own previous history frame (fresh guidance), then
the current frame, which the cache serves by extending that goal. Both frames come from the same AgentInput, so
a token's plan is the same whatever came before it. The timestamp comes from the Scene when NAVSIM passes one
(requires_scene), else from `navsim_log_path` (the log pickles: the current CAM_F0 path -> frame timestamp);
without either every scene gets fresh guidance on its current frame.

LiDAR is optional (`lidar: false`): upstream leaves `lidar_path` None on synthetic (navhard stage 2) and private
test scenes, where asking for LiDAR fails inside NAVSIM's loader; without it the agent sends an empty cloud.
"""

from __future__ import annotations

import contextlib
import os
import random
import threading
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

# Preset geometry (must equal Mimir's schemas/presets.py; Mimir's tests check it).
PRESETS: Dict[str, Dict[str, Tuple[float, float]]] = {
    "tiny": {"camera_hw": (64, 256), "bev_hw": (64, 64), "bev_x_range": (-16.0, 112.0),
             "bev_y_range": (-64.0, 64.0)},
    "paper": {"camera_hw": (256, 1024), "bev_hw": (256, 256), "bev_x_range": (-16.0, 112.0),
              "bev_y_range": (-64.0, 64.0)},
}
CAMERA_NAMES = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
STITCHED = ("cam_l0", "cam_f0", "cam_r0")  # TransFuser's front view, left to right
# TransFuser's cut: 28 px off the top and bottom of all three, 416 px off both sides of L0 and R0;
# 1920x1080 inputs give a 4096x1024 strip, resized to 1024x256.
CROP_TOP_BOTTOM_PX = 28
CROP_SIDE_PX = 416
TRANSFUSER_HW = (256, 1024)
# TransFuser's LiDAR filter without a ground plane: keep 0.2 m < z < 100 m (ego frame, rear axle).
LIDAR_MIN_Z_M = 0.2
LIDAR_MAX_Z_M = 100.0
COMMANDS = ("left", "straight", "right", "unknown")  # NAVSIM's one-hot order (left, forward, right, unknown)
POSE_DT_S = 0.5
NUM_POSES = 8
NODE_PORTS = {"world": 0, "slow_guidance": 1, "fast_planner": 2, "recorder": 3}  # runtime/transport.py
SENSOR_SCHEMA = "mimir.SensorFrame/1"
PLAN_SCHEMA = "mimir.Plan/1"


# --------------------------------------------------------------------------------------------- features
def stitch_cameras(l0: np.ndarray, f0: np.ndarray, r0: np.ndarray, out_hw: Sequence[int]) -> np.ndarray:
    """TransFuser's front strip (cut, L0 | F0 | R0, resized to 1024x256) resized to `out_hw`: uint8 (H, W, 3) RGB."""
    import cv2

    imgs = []
    for name, img, side in (("cam_l0", l0, CROP_SIDE_PX), ("cam_f0", f0, 0), ("cam_r0", r0, CROP_SIDE_PX)):
        img = np.asarray(img)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"{name} must be a uint8 (H, W, 3) image, got {img.dtype} {img.shape}")
        h, w = img.shape[:2]
        if h <= 2 * CROP_TOP_BOTTOM_PX or w <= 2 * side:
            raise ValueError(f"{name} is {w}x{h}, too small for TransFuser's cut")
        imgs.append(img[CROP_TOP_BOTTOM_PX:h - CROP_TOP_BOTTOM_PX, side:w - side])
    if len({i.shape[0] for i in imgs}) != 1:
        raise ValueError("cam_l0, cam_f0 and cam_r0 must have the same height")
    strip = cv2.resize(np.concatenate(imgs, axis=1), (TRANSFUSER_HW[1], TRANSFUSER_HW[0]))
    h, w = int(out_hw[0]), int(out_hw[1])
    if (h, w) != TRANSFUSER_HW:
        strip = cv2.resize(strip, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(strip, dtype=np.uint8)


def lidar_bev(points: np.ndarray, geometry: Dict[str, Tuple[float, float]]) -> np.ndarray:
    """(>=3, N) ego-frame points (x, y, z, ...) -> (1, H, W) uint8 hit counts (clipped at 255) on the preset grid.

    Grid as Mimir's BEV: row 0 is the far front (x = x_max), column 0 the far left (y = y_max); a point falls in
    cell (floor((x_max - x) / res_x), floor((y_max - y) / res_y)). Points outside TransFuser's z band are dropped.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 3:
        raise ValueError(f"lidar points must be (>=3, N), got {pts.shape}")
    h, w = int(geometry["bev_hw"][0]), int(geometry["bev_hw"][1])
    x0, x1 = geometry["bev_x_range"]
    y0, y1 = geometry["bev_y_range"]
    x, y, z = pts[0], pts[1], pts[2]
    keep = np.isfinite(x) & np.isfinite(y) & (z > LIDAR_MIN_Z_M) & (z < LIDAR_MAX_Z_M)
    row = np.floor((x1 - x[keep]) / ((x1 - x0) / h)).astype(np.int64)
    col = np.floor((y1 - y[keep]) / ((y1 - y0) / w)).astype(np.int64)
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    counts = np.bincount(row[inside] * w + col[inside], minlength=h * w)
    return np.minimum(counts, 255).astype(np.uint8).reshape(1, h, w)


def command_index(driving_command: Any) -> int:
    """NAVSIM's one-hot (left, forward, right, unknown) -> index into COMMANDS; all zeros -> unknown."""
    cmd = np.asarray(driving_command, dtype=np.float64).reshape(-1)
    if cmd.size != 4 or not np.all(np.isfinite(cmd)):
        raise ValueError(f"driving_command must be 4 finite values, got {cmd.tolist()}")
    return int(np.argmax(cmd)) if cmd.max() > 0 else 3


def frame_features(l0: np.ndarray, f0: np.ndarray, r0: np.ndarray, lidar_pc: np.ndarray, velocity: Any,
                   acceleration: Any, driving_command: Any, preset: str) -> Dict[str, Any]:
    """The SensorFrame fields of one NAVSIM frame: camera, lidar_bev, ego_velocity, ego_acceleration, command."""
    geo = PRESETS[preset]
    vel = np.asarray(velocity, dtype=np.float32).reshape(-1)
    acc = np.asarray(acceleration, dtype=np.float32).reshape(-1)
    if vel.size != 2 or acc.size != 2 or not (np.all(np.isfinite(vel)) and np.all(np.isfinite(acc))):
        raise ValueError("ego velocity and acceleration must be 2 finite values each")
    return {"camera": stitch_cameras(l0, f0, r0, geo["camera_hw"]), "lidar_bev": lidar_bev(lidar_pc, geo),
            "ego_velocity": vel, "ego_acceleration": acc, "command": command_index(driving_command)}


# ----------------------------------------------------------------------------------------------- SE(2)
def _wrap(a: float) -> float:
    return float(np.arctan2(np.sin(a), np.cos(a)))


def compose(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Pose b (in the frame of pose a) -> the frame a is expressed in."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], _wrap(a[2] + b[2])])


# ------------------------------------------------------------------------------------------------ wire
def _wire_array(arr: np.ndarray, dtype: str) -> Dict[str, Any]:
    a = np.ascontiguousarray(arr, dtype=np.dtype(dtype))
    return {"dtype": np.dtype(dtype).name, "shape": list(a.shape), "data": a.tobytes()}


def sensor_frame_payload(features: Dict[str, Any], ego_pose: Sequence[float], frame_id: int, episode: int,
                         stamp_ns: int, scenario: str = "navsim") -> bytes:
    """msgpack bytes of a `mimir.SensorFrame/1` (the field set, dtypes and shapes schemas/messages.py validates)."""
    import msgpack

    msg = {
        "schema": SENSOR_SCHEMA, "mono_ns": time.monotonic_ns(), "stamp_ns": int(stamp_ns), "frame_id": int(frame_id),
        "valid": True, "source": "navsim_agent",
        "ego_pose": _wire_array(np.asarray(ego_pose, dtype=np.float64), "float64"),
        "ego_velocity": _wire_array(features["ego_velocity"], "float32"),
        "ego_acceleration": _wire_array(features["ego_acceleration"], "float32"),
        "command": int(features["command"]),
        "camera": _wire_array(features["camera"], "uint8"),
        "lidar_bev": _wire_array(features["lidar_bev"], "uint8"),
        "scenario": str(scenario)[:128], "episode": int(episode),
    }
    return msgpack.packb(msg, use_bin_type=True)


def parse_plan(payload: bytes) -> Optional[Dict[str, Any]]:
    """A `mimir.Plan/1` payload -> {frame_id, stamp_ns, poses (8, 3) float64, mode, valid}; None if it is not one."""
    import msgpack

    try:
        d = msgpack.unpackb(payload, raw=False)
        if not isinstance(d, dict) or d.get("schema") != PLAN_SCHEMA:
            return None
        p = d["poses"]
        if p["dtype"] != "float32" or list(p["shape"]) != [NUM_POSES, 3] or len(p["data"]) != NUM_POSES * 12:
            return None
        poses = np.frombuffer(p["data"], dtype=np.float32).reshape(NUM_POSES, 3).astype(np.float64)
        if not np.all(np.isfinite(poses)):
            return None
        return {"frame_id": int(d["frame_id"]), "stamp_ns": int(d["stamp_ns"]), "poses": poses,
                "mode": str(d.get("guidance_mode", "")), "valid": bool(d.get("valid", True))}
    except Exception:  # noqa: BLE001 - anything malformed is simply not our plan
        return None


def zenoh_config(base_port: int, unix_dir: Optional[str] = None) -> Any:
    """Peer config in the stack's loopback mesh, in the world's slot: scouting off, explicit 127.0.0.1 endpoints."""
    import json

    import zenoh

    def endpoint(node: str) -> str:
        if unix_dir:
            return "unixsock-stream/" + os.path.join(os.path.abspath(unix_dir), node + ".sock")
        return "tcp/127.0.0.1:%d" % (base_port + NODE_PORTS[node])

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(False))
    cfg.insert_json5("scouting/gossip/enabled", json.dumps(False))
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint("world")]))
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint(n) for n in NODE_PORTS if n != "world"]))
    cfg.insert_json5("adminspace/enabled", json.dumps(False))
    return cfg


_SESSIONS: Dict[Tuple[int, Optional[str]], Any] = {}


def shared_session(base_port: int, unix_dir: Optional[str]) -> Any:
    """One zenoh session per process and endpoint: NAVSIM may instantiate the agent more than once per worker,
    and only one of them can listen on the world's port."""
    import zenoh

    key = (int(base_port), unix_dir)
    if key not in _SESSIONS:
        if unix_dir:
            os.makedirs(unix_dir, exist_ok=True)
        try:
            _SESSIONS[key] = zenoh.open(zenoh_config(base_port, unix_dir))
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError; the message is what matters
            raise RuntimeError("MimirAgent cannot listen on the stack's world endpoint (port %d): %s; is another "
                               "NAVSIM worker or a Mimir world already there? run NAVSIM with worker=sequential"
                               % (base_port, exc)) from None
    return _SESSIONS[key]


# ------------------------------------------------------------------------------------- scenes and time
def step_of(timestamp_us: Any) -> int:
    """A frame's 0.5 s step: OpenScene timestamps are microseconds 0.5 s apart (jitter far below 0.25 s)."""
    return int(round(int(timestamp_us) / (POSE_DT_S * 1e6)))


def log_timestamps(path: str) -> Dict[str, int]:
    """{CAM_F0 image file name: frame timestamp (us)} of one OpenScene log pickle ({} if it cannot be read).

    A plain pickle.load: this runs inside NAVSIM, on the logs NAVSIM's own loader unpickles the same way, and this
    file may import nothing of ours (so not datasources.safe_pickle, which the converter uses on logs from
    anywhere)."""
    import pickle

    try:
        with open(path, "rb") as f:
            frames = pickle.load(f)
        return {os.path.basename(str(fr["cams"]["CAM_F0"]["data_path"])): int(fr["timestamp"]) for fr in frames}
    except (OSError, pickle.UnpicklingError, EOFError, KeyError, TypeError, ValueError):
        return {}


def check_sampling(sampling: Any) -> None:
    """The agent plans 8 poses 0.5 s apart (4 s); any other trajectory_sampling is an error, not ignored."""
    if sampling is None:
        return
    n = getattr(sampling, "num_poses", None)
    dt = getattr(sampling, "interval_length", None)
    if n != NUM_POSES or dt is None or abs(float(dt) - POSE_DT_S) > 1e-9:
        raise ValueError("MimirAgent plans %d poses %.1f s apart (4 s); trajectory_sampling asks for %s poses at "
                         "%s s: set time_horizon: 4 and interval_length: 0.5 in the agent YAML"
                         % (NUM_POSES, POSE_DT_S, n, dt))


# ----------------------------------------------------------------------------------------- NAVSIM API
_API: Dict[str, Any] = {}


def use_navsim_api(sensor_config: Any, trajectory: Any, trajectory_sampling: Any) -> None:
    """Plug the classes to build results with (NAVSIM's, or stand-ins mirroring them in tests and harnesses)."""
    _API.update(SensorConfig=sensor_config, Trajectory=trajectory, TrajectorySampling=trajectory_sampling)


def navsim_api() -> Dict[str, Any]:
    """NAVSIM's SensorConfig, Trajectory and nuPlan's TrajectorySampling, imported on first use."""
    if not _API:
        try:
            from navsim.common.dataclasses import SensorConfig, Trajectory
            from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
        except ImportError as exc:
            raise RuntimeError(f"MimirAgent needs NAVSIM's classes ({exc}); run it inside NAVSIM's environment "
                               "or call use_navsim_api(...) first") from None
        use_navsim_api(SensorConfig, Trajectory, TrajectorySampling)
    return _API


try:  # inside NAVSIM: a real AbstractAgent (a torch.nn.Module); elsewhere a plain base with its constructor
    from navsim.agents.abstract_agent import AbstractAgent as _AgentBase
except ImportError:
    class _AgentBase:  # type: ignore[no-redef]
        def __init__(self, trajectory_sampling: Any = None, requires_scene: bool = False) -> None:
            self._trajectory_sampling = trajectory_sampling
            self.requires_scene = requires_scene


class MimirAgent(_AgentBase):
    """NAVSIM agent whose planner is a live `mimir launch --profile navsim` stack (see the module docstring)."""

    def __init__(self, trajectory_sampling: Any = None, preset: str = "tiny", namespace: str = "default",
                 base_port: int = 7447, unix_dir: Optional[str] = None, connect_timeout_s: float = 60.0,
                 plan_timeout_s: float = 60.0, requires_scene: bool = False, lidar: bool = True,
                 navsim_log_path: Optional[str] = None) -> None:
        check_sampling(trajectory_sampling)
        try:  # NAVSIM v2's AbstractAgent takes the sampling; v1's takes only requires_scene
            super().__init__(trajectory_sampling=trajectory_sampling, requires_scene=requires_scene)
        except TypeError:
            super().__init__(requires_scene=requires_scene)
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        if not namespace or not all(c.isalnum() or c in "-_" for c in namespace):
            raise ValueError(f"namespace {namespace!r} must be letters, digits, '-' or '_'")
        self._sampling_arg = trajectory_sampling
        self.preset = preset
        self.namespace = namespace
        self.base_port = int(base_port)
        self.unix_dir = unix_dir
        self.connect_timeout_s = float(connect_timeout_s)
        self.plan_timeout_s = float(plan_timeout_s)
        self.lidar = bool(lidar)
        self.navsim_log_path = navsim_log_path
        self._session: Any = None
        self._pub: Any = None
        self._sub: Any = None
        self._cond = threading.Condition()
        self._plans: Dict[int, Dict[str, Any]] = {}
        self._episode = random.randrange(1, 1000) * 1000  # fresh episode ids per process, never the previous run's
        self._log_index: Dict[str, Dict[str, int]] = {}
        self.modes: Dict[str, int] = {}
        self.scenes: Dict[Tuple[str, int], str] = {}  # (log, 0.5 s step) -> the served plan's guidance mode
        # scenes served with fresh guidance on their current frame although the schedule says otherwise, and why
        self.fallbacks: Dict[str, int] = {}

    # --- NAVSIM's AbstractAgent interface -----------------------------------------------------------------
    def name(self) -> str:
        return "mimir_live"

    def get_sensor_config(self) -> Any:
        """The three front cameras (and the merged LiDAR unless `lidar: false`) of the current and the previous
        history frame (indices 3 and 2 of 4): the previous one seeds the goal cache on odd steps. Index lists, not
        True, which would also load future frames (navtrain ships none)."""
        api = navsim_api()
        frames = [2, 3]
        return api["SensorConfig"](cam_f0=frames, cam_l0=frames, cam_l1=False, cam_l2=False, cam_r0=frames,
                                   cam_r1=False, cam_r2=False, cam_b0=False, lidar_pc=frames if self.lidar else False)

    def initialize(self) -> None:
        """Join the stack's zenoh mesh and wait (bounded) until its planner is alive."""
        try:
            import msgpack  # noqa: F401
            import zenoh  # noqa: F401
        except ImportError as exc:
            raise RuntimeError(f"MimirAgent needs eclipse-zenoh and msgpack ({exc}): "
                               "pip install 'eclipse-zenoh==1.10.*' msgpack") from None
        if self._session is None:
            self._session = shared_session(self.base_port, self.unix_dir)
            prefix = "mimir/%s/" % self.namespace
            self._pub = self._session.declare_publisher(prefix + "sensors/frame")
            self._sub = self._session.declare_subscriber(prefix + "plan", self._on_plan)
        deadline = time.monotonic() + self.connect_timeout_s
        while True:
            alive = self.alive_nodes()
            if "fast_planner" in alive:
                return
            if time.monotonic() >= deadline:
                where = self.unix_dir or "tcp/127.0.0.1:%d-%d" % (self.base_port, self.base_port + 3)
                raise RuntimeError(
                    "no Mimir planner alive on namespace %r at %s after %.0f s (alive: %s); start the stack with "
                    "`mimir launch --profile navsim` (and MIMIR_ZENOH_BASE_PORT=%d if you changed the port)"
                    % (self.namespace, where, self.connect_timeout_s, ", ".join(sorted(alive)) or "none",
                       self.base_port))
            time.sleep(0.2)

    def compute_trajectory(self, agent_input: Any, scene: Any = None) -> Any:
        """AgentInput -> SensorFrame(s) -> the stack -> Plan -> Trajectory (8 poses at 0.5 s, current ego frame).
        `scene` is what NAVSIM passes with requires_scene (its metadata gives the log and timestamp)."""
        if self._session is None:
            self.initialize()
        key = self.scene_key(agent_input, scene)
        plan = None
        for payload, frame_id, stamp_ns in self.scene_messages(agent_input, key):
            plan = self._request(payload, frame_id, stamp_ns)
        self.modes[plan["mode"]] = self.modes.get(plan["mode"], 0) + 1
        if key is not None:
            self.scenes[key] = plan["mode"]
        api = navsim_api()
        sampling = self._sampling_arg or getattr(self, "_trajectory_sampling", None)
        if sampling is None:
            sampling = api["TrajectorySampling"](time_horizon=NUM_POSES * POSE_DT_S, interval_length=POSE_DT_S)
        return api["Trajectory"](plan["poses"].astype(np.float32), sampling)

    # --- ours ----------------------------------------------------------------------------------------------
    def scene_key(self, agent_input: Any, scene: Any = None) -> Optional[Tuple[str, int]]:
        """(log name, 0.5 s step of the current frame's timestamp) or None when neither the Scene nor the log
        pickles (navsim_log_path, found from the current CAM_F0 path) tell the timestamp."""
        if scene is not None:
            meta = scene.scene_metadata
            now = scene.frames[meta.num_history_frames - 1]
            return str(meta.log_name), step_of(now.timestamp)
        if self.navsim_log_path is None:
            return None
        path = getattr(agent_input.cameras[-1].cam_f0, "camera_path", None)  # NAVSIM v2 keeps it; v1 does not
        if path is None:
            return None
        parts = os.path.normpath(str(path)).split(os.sep)
        if len(parts) < 3:
            return None
        log = parts[-3]
        if log not in self._log_index:
            self._log_index[log] = log_timestamps(os.path.join(self.navsim_log_path, log + ".pkl"))
        ts = self._log_index[log].get(parts[-1])
        return None if ts is None else (log, step_of(ts))

    def scene_messages(self, agent_input: Any, key: Optional[Tuple[str, int]]) -> List[Tuple[bytes, int, int]]:
        """The SensorFrame payloads (payload, frame_id, stamp_ns) that serve this scene, as one new episode: the
        current frame alone (even step, or no timestamp), or on an odd step the previous history frame then the
        current one, so the goal cache extends the previous frame's guidance as it would on a car."""
        statuses = list(agent_input.ego_statuses)
        if not statuses:
            raise ValueError("AgentInput has no ego_statuses")
        history = np.array([np.asarray(st.ego_pose, dtype=np.float64).reshape(3) for st in statuses])
        now = len(statuses) - 1
        frames = [now]
        if key is None:
            self.fallbacks["no_timestamp"] = self.fallbacks.get("no_timestamp", 0) + 1
        elif key[1] % 2 == 1 and now >= 1 and self._has_images(agent_input, now - 1):
            frames = [now - 1, now]
        elif key[1] % 2 == 1:
            self.fallbacks["no_previous_frame"] = self.fallbacks.get("no_previous_frame", 0) + 1
        self._episode += 1
        out = []
        for frame_id, j in enumerate(frames):
            feats = self._features(agent_input, j)
            stamp_ns = (self._episode * 10 + frame_id) * int(POSE_DT_S * 1e9)  # unique, 0.5 s apart in an episode
            out.append((sensor_frame_payload(feats, history[j], frame_id, self._episode, stamp_ns), frame_id,
                        stamp_ns))
        return out

    def _has_images(self, agent_input: Any, j: int) -> bool:
        cams = agent_input.cameras[j]
        return all(getattr(cams, n).image is not None and np.asarray(getattr(cams, n).image).size for n in STITCHED)

    def _features(self, agent_input: Any, j: int) -> Dict[str, Any]:
        """frame_features of history frame j of the AgentInput (no LiDAR: an empty cloud)."""
        cams = agent_input.cameras[j]
        images = []
        for name in STITCHED:
            img = getattr(cams, name).image
            if img is None or np.asarray(img).size == 0:
                raise ValueError(f"AgentInput's history frame {j} has no {name} image; get_sensor_config() asks "
                                 "for it")
            images.append(np.asarray(img))
        lidar = agent_input.lidars[j].lidar_pc if self.lidar else None
        if lidar is None or np.asarray(lidar).size == 0:
            lidar = np.zeros((6, 0), dtype=np.float32)
        st = agent_input.ego_statuses[j]
        return frame_features(images[0], images[1], images[2], lidar, st.ego_velocity, st.ego_acceleration,
                              st.driving_command, self.preset)

    def _request(self, payload: bytes, frame_id: int, stamp_ns: int) -> Dict[str, Any]:
        """Publish one frame and wait (bounded) for its plan."""
        with self._cond:
            self._plans.clear()
        self._pub.put(payload)
        deadline = time.monotonic() + self.plan_timeout_s
        with self._cond:
            while not (frame_id in self._plans and self._plans[frame_id]["stamp_ns"] == stamp_ns):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RuntimeError("no plan from the Mimir stack for frame %d within %.0f s (is "
                                       "`mimir launch --profile navsim` still running?)"
                                       % (frame_id, self.plan_timeout_s))
                self._cond.wait(left)
            return self._plans.pop(frame_id)

    def alive_nodes(self, timeout_s: float = 1.0) -> List[str]:
        """Names of the stack's nodes whose liveliness tokens are up."""
        prefix = "mimir/%s/alive/" % self.namespace
        names = []
        for reply in self._session.liveliness().get(prefix + "*", timeout=timeout_s):
            ok = getattr(reply, "ok", None)
            if ok is not None:
                names.append(str(ok.key_expr)[len(prefix):])
        return names

    def _on_plan(self, sample: Any) -> None:
        plan = parse_plan(sample.payload.to_bytes())
        if plan is None:
            return
        with self._cond:
            self._plans[plan["frame_id"]] = plan
            self._cond.notify_all()

    def close(self) -> None:
        """Leave the mesh (NAVSIM never calls this; the process exit does the same)."""
        if self._session is None:
            return
        for handle in (self._sub, self._pub):
            with contextlib.suppress(Exception):  # already gone with the session
                handle.undeclare()
        key = (self.base_port, self.unix_dir)
        if _SESSIONS.get(key) is self._session:
            del _SESSIONS[key]
            self._session.close()
        self._session = self._pub = self._sub = None
