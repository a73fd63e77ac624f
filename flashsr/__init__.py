"""flashsr: LiDAR super-resolution (FLASH, TULIP and baselines) with data, training, evaluation and inference tools."""
__version__ = "0.1.0"
