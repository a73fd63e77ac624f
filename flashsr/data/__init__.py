"""Datasets: discovery of KITTI/plain layouts, splits by drive, the prepare step and the training Dataset."""
from flashsr.data.dataset import Augment, RangePairDataset, load_range_image
from flashsr.data.layouts import find_scans, group_of, real_data_root
from flashsr.data.split import check_disjoint, read_split, split_dataset

__all__ = ["Augment", "RangePairDataset", "load_range_image", "find_scans", "group_of", "real_data_root", "check_disjoint",
           "read_split", "split_dataset"]
