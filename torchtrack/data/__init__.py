"""Data-set reading and validation (observations only: cameras, images, initial pose), atomic writers, and the
ground-truth file (read only by synth, report and tests)."""

from torchtrack.data.dataset import Dataset, load_dataset, load_init_pose, png_size, read_png
from torchtrack.data.groundtruth import GROUNDTRUTH_FILE, GroundTruth, load_groundtruth, save_groundtruth
from torchtrack.data.writing import save_init_pose, write_frame_png

__all__ = ["Dataset", "load_dataset", "load_init_pose", "png_size", "read_png",
           "GROUNDTRUTH_FILE", "GroundTruth", "load_groundtruth", "save_groundtruth",
           "save_init_pose", "write_frame_png"]
