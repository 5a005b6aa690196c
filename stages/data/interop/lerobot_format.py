"""LeRobotDataset v3.0 as this project writes and reads it: the paths, limits and feature
names of the format (LeRobot's own values), and the mapping between craft's obs keys and
LeRobot's features. Shared by the exporter (:mod:`stages.data.interop.lerobot`), its file writers
(:mod:`stages.data.interop.lerobot_files`), the reader (:mod:`stages.data.interop.lerobot_read`) and the
importer (:mod:`stages.data.interop.lerobot_import`).
"""

from __future__ import annotations

from typing import Any

from stages.common.errors import BadInput

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk directory
DATA_FILES_SIZE_IN_MB = 100  # a new data file once one reaches this (LeRobot's defaults)
VIDEO_FILES_SIZE_IN_MB = 200
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CRAFT_PATH = "meta/craft.json"  # where the export came from (LeRobot ignores it)
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
TOLERANCE_S = 1e-4  # LeRobot's: a data timestamp and its video frame agree to this
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
NEEDS = "craft export lerobot needs pyarrow and av: pip install 'craft[lerobot]'"

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))  # stages.sim.robot.ARM_JOINTS
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
# craft obs key -> (LeRobot feature, the names of its dimensions). Keys that share a feature
# are its parts, in this order: observation.state is the arm's joints then the fingers', as a
# LeRobot robot's state holds its gripper (what LeRobot's policies read as proprioception).
FEATURES: dict[str, tuple[str, tuple[str, ...]]] = {
    "robot0_joint_pos": ("observation.state", ARM_JOINTS),
    "robot0_gripper_qpos": ("observation.state", FINGER_JOINTS),
    "robot0_joint_vel": ("observation.velocity", ARM_JOINTS),
    "robot0_joint_torque": ("observation.effort", ARM_JOINTS),
    "robot0_tau_ext": ("observation.tau_ext", ARM_JOINTS),
    "robot0_eef_pos": ("observation.eef_pos", ("x", "y", "z")),
    # position in the tcp frame, then the rotation's first two columns (stages.sim.env)
    "privileged_object_pose": ("observation.privileged_object_pose",
                               ("x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21")),
}
# where an export before the fingers joined observation.state kept them (the importer reads it)
LEGACY_FEATURES = {"robot0_gripper_qpos": "observation.gripper"}
ACTION = "action"
ACTION_NAMES = (*ARM_JOINTS, "gripper")
REWARD, DONE = "next.reward", "next.done"
CAMERAS = {"agentview_image": "observation.images.agentview",
           "robot0_eye_in_hand_image": "observation.images.eye_in_hand"}
# LeRobot's DEFAULT_FEATURES, in its order
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                  "index": "int64", "task_index": "int64"}
# --codec -> the PyAV encoder and its options ({crf} filled in); g=2 as LeRobot encodes
CODECS = {
    "h264": ("libx264", {"g": "2", "preset": "medium"}),
    "av1": ("libsvtav1", {"g": "2", "preset": "8"}),
}
# near-lossless: on rendered 32 px craft frames the mean error is 2.7 (of 255) at crf 10 and
# 2.4 lossless (crf 0), which is yuv420p's chroma subsampling; a High-profile h264 stream
DEFAULT_CRF = 10


def deps(needs: str = NEEDS) -> tuple[Any, Any, Any]:
    """(pyarrow, pyarrow.parquet, av), or BadInput ``needs`` (how to install them)."""
    try:
        import av
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise BadInput(needs) from None
    return pa, pq, av


def present(missing: tuple[str, ...] | list[str] = ()) -> tuple[
        dict[str, tuple[str, tuple[str, ...]]], dict[str, str]]:
    """(``FEATURES``, ``CAMERAS``) without the entries of the ``missing`` streams: what the
    export of a dataset lacking them writes."""
    return ({k: v for k, v in FEATURES.items() if k not in missing},
            {k: v for k, v in CAMERAS.items() if k not in missing})


def layout(features: dict[str, tuple[str, tuple[str, ...]]]
           ) -> dict[str, tuple[tuple[str, tuple[str, ...]], ...]]:
    """LeRobot feature -> its parts, (craft key, the names of its dimensions), in order: the
    columns an export writes (a feature is its parts' values side by side)."""
    out: dict[str, list[tuple[str, tuple[str, ...]]]] = {}
    for key, (feature, names) in features.items():
        out.setdefault(feature, []).append((key, names))
    return {feature: tuple(parts) for feature, parts in out.items()}


def names_of(parts: tuple[tuple[str, tuple[str, ...]], ...]) -> tuple[str, ...]:
    """The names of a feature's dimensions: its parts' one after another."""
    return tuple(name for _, names in parts for name in names)
