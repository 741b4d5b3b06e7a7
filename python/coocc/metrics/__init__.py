"""Occupancy metrics: the voxel confusion matrix (mIoU, geometry IoU) and RayIoU."""

from coocc.metrics.confusion import ConfusionMatrix
from coocc.metrics.ray_iou import RayIoU, query_directions, query_origins

__all__ = ["ConfusionMatrix", "RayIoU", "query_directions", "query_origins"]
