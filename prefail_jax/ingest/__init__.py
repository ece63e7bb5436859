"""Real robot recordings in: readers, alignment, masks, annotations, and the writer of the project's
dataset format (``python -m prefail_jax.ingest SRC --out DATASET``). Needs ``pip install -e ".[real]"``
for ROS bags (``rosbags``) and LeRobot directories (``pyarrow``)."""

from prefail_jax.ingest.align import Aligned, align, annotated_frames
from prefail_jax.ingest.annotations import load_annotations, parse_annotation
from prefail_jax.ingest.build import IngestConfig, ingest
from prefail_jax.ingest.recording import TEST_TOPICS, RecordingConfig, write_test_recording
from prefail_jax.ingest.episode import Annotation, CameraStream, Episode, JointStream, RecordingError
from prefail_jax.ingest.readers import BagTopics, FolderLayout, LeRobotKeys, read_folder, read_lerobot, read_rosbag
from prefail_jax.ingest.segment import SegmentConfig, segment

__all__ = ["Aligned", "Annotation", "BagTopics", "CameraStream", "Episode", "FolderLayout", "IngestConfig",
           "JointStream", "LeRobotKeys", "RecordingConfig", "RecordingError", "TEST_TOPICS", "SegmentConfig", "align",
           "annotated_frames", "ingest", "load_annotations", "parse_annotation", "read_folder", "read_lerobot",
           "read_rosbag", "segment", "write_test_recording"]
