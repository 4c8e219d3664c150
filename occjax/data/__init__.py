"""KITTI object data: files, boxes, class maps, splits, dataset index."""

from occjax.data.boxes import (
    box_bottom_z,
    box_corners,
    boxes_to_camera,
    labels_to_boxes,
    points_in_boxes,
    points_to_box_frame,
    project_velo_to_image,
)
from occjax.data.classes import CLASSES_5, CLASSES_7, IGNORED, class_index, class_names
from occjax.data.kitti import (
    Calib,
    Frame,
    KittiFormatError,
    ObjectLabel,
    load_frame,
    read_calib,
    read_labels,
    read_velodyne,
    write_calib,
    write_labels,
    write_velodyne,
)
from occjax.data.objects import (
    KittiIndex,
    ObjectRecord,
    ObjectSample,
    build_index,
    find_kitti_root,
    frame_objects,
    list_frames,
    object_samples,
)
from occjax.data.splits import read_split_file, split_frames, write_split_file
