"""Label definitions: SemanticKITTI (19 classes) and nuScenes lidarseg (16 classes).

Train id 0 is the ignore class everywhere. These are the package's own copy of the
public dataset facts (SemanticKITTI API config, nuScenes lidarseg), so nothing is read
from outside the package at run time.
"""

from __future__ import annotations

import dataclasses

import numpy as np

IGNORE_ID = 0


@dataclasses.dataclass(frozen=True)
class LabelSet:
    """A dataset's label space.

    Attributes:
      name: dataset name.
      class_names: names of train ids 0..C (index 0 = ignore).
      learning_map: raw id -> train id.
      learning_map_inv: train id -> raw id (for submissions).
      colors_rgb: train id -> RGB colour (uint8).
      frequencies: train id -> fraction of points (index 0 = unlabelled).
      thing_ids: train ids of the panoptic "thing" classes.
      min_points: minimum segment size for panoptic FP/FN.
      content: (raw id, fraction of points) in the order of the dataset's label config
        (SemanticKITTI: semantic-kitti.yaml's ``content``), full precision; None if the
        dataset publishes none.
    """

    name: str
    class_names: tuple[str, ...]
    learning_map: dict[int, int]
    learning_map_inv: dict[int, int]
    colors_rgb: tuple[tuple[int, int, int], ...]
    frequencies: tuple[float, ...]
    thing_ids: tuple[int, ...]
    min_points: int
    content: tuple[tuple[int, float], ...] | None = None

    @property
    def num_classes(self) -> int:
        """Number of classes including the ignore class 0."""
        return len(self.class_names)

    @property
    def stuff_ids(self) -> tuple[int, ...]:
        return tuple(c for c in range(1, self.num_classes) if c not in self.thing_ids)

    @property
    def max_raw_id(self) -> int:
        return max(self.learning_map)

    def lut(self) -> np.ndarray:
        """Raw -> train id lookup table; unknown raw ids map to -1."""
        table = np.full(self.max_raw_id + 1, -1, dtype=np.int32)
        for raw, train in self.learning_map.items():
            table[raw] = train
        return table

    def inverse_lut(self) -> np.ndarray:
        """Train id -> raw id lookup table (uint32)."""
        table = np.zeros(self.num_classes, dtype=np.uint32)
        for train, raw in self.learning_map_inv.items():
            table[train] = raw
        return table

    def class_weights(self, eps: float = 0.001) -> np.ndarray:
        """Inverse-frequency weights 1/(f + eps) with the ignore class set to 0."""
        w = 1.0 / (np.asarray(self.frequencies, np.float64) + eps)
        w[IGNORE_ID] = 0.0
        return w.astype(np.float32)

    def content_weights(self, eps: float = 0.001) -> np.ndarray:
        """1/(content_c + eps) from the raw-id ``content``, ignore class 0, computed as
        RangeNet++'s and SalsaNext's trainers compute theirs (a float32 vector summed in
        the label config's order, then ``1 / (content + epsilon_w)`` in float32), so the
        result equals their ``loss_w`` bit for bit."""
        if self.content is None:
            raise ValueError(f"{self.name}: the label set has no content frequencies")
        c = np.zeros(self.num_classes, np.float32)
        for raw, fraction in self.content:
            t = self.learning_map[raw]
            c[t] = np.float32(c[t] + np.float32(fraction))
        w = np.float32(1.0) / (c + np.float32(eps))
        w[IGNORE_ID] = 0.0
        return w

    def color_lut(self) -> np.ndarray:
        """[C, 3] uint8 RGB colours by train id."""
        return np.asarray(self.colors_rgb, dtype=np.uint8)


class UnknownLabelError(ValueError):
    """A label file holds raw ids outside the dataset's label map."""


def remap(raw: np.ndarray, labels: LabelSet, source: str = "<array>") -> np.ndarray:
    """Map raw semantic ids to train ids (int32); unknown ids raise naming `source`."""
    raw = np.asarray(raw)
    lut = labels.lut()
    out_of_range = raw > labels.max_raw_id
    if out_of_range.any():
        bad = np.unique(raw[out_of_range])[:10]
        raise UnknownLabelError(
            f"{source}: unknown raw {labels.name} label ids {bad.tolist()} "
            f"({int(out_of_range.sum())} points)"
        )
    train = lut[raw]
    if (train < 0).any():
        bad = np.unique(raw[train < 0])[:10]
        raise UnknownLabelError(
            f"{source}: unknown raw {labels.name} label ids {bad.tolist()} "
            f"({int((train < 0).sum())} points)"
        )
    return train


def _bgr(b: int, g: int, r: int) -> tuple[int, int, int]:
    return (r, g, b)


SEMANTIC_KITTI = LabelSet(
    name="semantic_kitti",
    class_names=(
        "unlabeled",
        "car",
        "bicycle",
        "motorcycle",
        "truck",
        "other-vehicle",
        "person",
        "bicyclist",
        "motorcyclist",
        "road",
        "parking",
        "sidewalk",
        "other-ground",
        "building",
        "fence",
        "vegetation",
        "trunk",
        "terrain",
        "pole",
        "traffic-sign",
    ),
    learning_map={
        0: 0,
        1: 0,
        10: 1,
        11: 2,
        13: 5,
        15: 3,
        16: 5,
        18: 4,
        20: 5,
        30: 6,
        31: 7,
        32: 8,
        40: 9,
        44: 10,
        48: 11,
        49: 12,
        50: 13,
        51: 14,
        52: 0,
        60: 9,
        70: 15,
        71: 16,
        72: 17,
        80: 18,
        81: 19,
        99: 0,
        252: 1,
        253: 7,
        254: 6,
        255: 8,
        256: 5,
        257: 5,
        258: 4,
        259: 5,
    },
    learning_map_inv={
        0: 0,
        1: 10,
        2: 11,
        3: 15,
        4: 18,
        5: 20,
        6: 30,
        7: 31,
        8: 32,
        9: 40,
        10: 44,
        11: 48,
        12: 49,
        13: 50,
        14: 51,
        15: 70,
        16: 71,
        17: 72,
        18: 80,
        19: 81,
    },
    # The official colour map is BGR; stored here as RGB.
    colors_rgb=(
        _bgr(0, 0, 0),
        _bgr(245, 150, 100),
        _bgr(245, 230, 100),
        _bgr(150, 60, 30),
        _bgr(180, 30, 80),
        _bgr(255, 0, 0),
        _bgr(30, 30, 255),
        _bgr(200, 40, 255),
        _bgr(90, 30, 150),
        _bgr(255, 0, 255),
        _bgr(255, 150, 255),
        _bgr(75, 0, 75),
        _bgr(75, 0, 175),
        _bgr(0, 200, 255),
        _bgr(50, 120, 255),
        _bgr(0, 175, 0),
        _bgr(0, 60, 135),
        _bgr(80, 240, 150),
        _bgr(150, 240, 255),
        _bgr(0, 0, 255),
    ),
    frequencies=(
        0.0315,
        0.0426,
        1.66e-4,
        3.98e-4,
        0.00216,
        0.00181,
        3.38e-4,
        1.27e-4,
        3.75e-5,
        0.1988,
        0.0147,
        0.1439,
        0.0039,
        0.1327,
        0.0724,
        0.2668,
        0.0060,
        0.0781,
        0.00286,
        6.16e-4,
    ),
    thing_ids=(1, 2, 3, 4, 5, 6, 7, 8),
    min_points=50,
    # semantic-kitti.yaml's content (the SemanticKITTI API's label config): raw id ->
    # fraction of the training points, in its order; `frequencies` above round its sums
    content=(
        (0, 0.018889854628292943),
        (1, 0.0002937197336781505),
        (10, 0.040818519255974316),
        (11, 0.00016609538710764618),
        (13, 2.7879693665067774e-05),
        (15, 0.00039838616015114444),
        (16, 0.0),
        (18, 0.0020633612104619787),
        (20, 0.0016218197275284021),
        (30, 0.00017698551338515307),
        (31, 1.1065903904919655e-08),
        (32, 5.532951952459828e-09),
        (40, 0.1987493871255525),
        (44, 0.014717169549888214),
        (48, 0.14392298360372),
        (49, 0.0039048553037472045),
        (50, 0.1326861944777486),
        (51, 0.0723592229456223),
        (52, 0.002395131480328884),
        (60, 4.7084144280367186e-05),
        (70, 0.26681502148037506),
        (71, 0.006035012012626033),
        (72, 0.07814222006271769),
        (80, 0.002855498193863172),
        (81, 0.0006155958086189918),
        (99, 0.009923127583046915),
        (252, 0.001789309418528068),
        (253, 0.00012709999297008662),
        (254, 0.00016059776092534436),
        (255, 3.745553104802113e-05),
        (256, 0.0),
        (257, 0.00011351574470342043),
        (258, 0.00010157861367183268),
        (259, 4.3840131989471124e-05),
    ),
)

# Raw SemanticKITTI ids by name, used by the synthetic scene generator.
KITTI_RAW = {
    "unlabeled": 0,
    "outlier": 1,
    "car": 10,
    "bicycle": 11,
    "bus": 13,
    "motorcycle": 15,
    "on-rails": 16,
    "truck": 18,
    "other-vehicle": 20,
    "person": 30,
    "bicyclist": 31,
    "motorcyclist": 32,
    "road": 40,
    "parking": 44,
    "sidewalk": 48,
    "other-ground": 49,
    "building": 50,
    "fence": 51,
    "other-structure": 52,
    "lane-marking": 60,
    "vegetation": 70,
    "trunk": 71,
    "terrain": 72,
    "pole": 80,
    "traffic-sign": 81,
    "other-object": 99,
}

# RangePaste's tail classes (paper §3.2): SemanticKITTI's rare classes.
KITTI_TAIL_CLASSES = (2, 3, 4, 5, 6, 7, 8, 12, 16, 18, 19)
# nuScenes has no list in the paper; ours: its classes rarer than 0.6% of the points (the
# largest frequency among the SemanticKITTI tail classes).
NUSCENES_TAIL_CLASSES = (2, 3, 5, 6, 7, 8, 9)

_NUSCENES_MAP = {r: 0 for r in (0, 1, 5, 7, 8, 10, 11, 13, 19, 20, 29, 31)}
_NUSCENES_MAP.update(
    {
        9: 1,
        14: 2,
        15: 3,
        16: 3,
        17: 4,
        18: 5,
        21: 6,
        2: 7,
        3: 7,
        4: 7,
        6: 7,
        12: 8,
        22: 9,
        23: 10,
        24: 11,
        25: 12,
        26: 13,
        27: 14,
        28: 15,
        30: 16,
    }
)

NUSCENES = LabelSet(
    name="nuscenes",
    class_names=(
        "ignore",
        "barrier",
        "bicycle",
        "bus",
        "car",
        "construction_vehicle",
        "motorcycle",
        "pedestrian",
        "traffic_cone",
        "trailer",
        "truck",
        "driveable_surface",
        "other_flat",
        "sidewalk",
        "terrain",
        "manmade",
        "vegetation",
    ),
    learning_map=dict(sorted(_NUSCENES_MAP.items())),
    # Representative raw id per class (nuScenes lidarseg category index).
    learning_map_inv={
        0: 0,
        1: 9,
        2: 14,
        3: 16,
        4: 17,
        5: 18,
        6: 21,
        7: 2,
        8: 12,
        9: 22,
        10: 23,
        11: 24,
        12: 25,
        13: 26,
        14: 27,
        15: 28,
        16: 30,
    },
    # nuScenes devkit colour palette for the 16 merged classes.
    colors_rgb=(
        (0, 0, 0),
        (112, 128, 144),
        (220, 20, 60),
        (255, 127, 80),
        (255, 158, 0),
        (233, 150, 70),
        (255, 61, 99),
        (0, 0, 230),
        (47, 79, 79),
        (255, 140, 0),
        (255, 99, 71),
        (0, 207, 191),
        (175, 0, 75),
        (75, 0, 75),
        (112, 180, 60),
        (222, 184, 135),
        (0, 175, 0),
    ),
    # Approximate point fractions of the nuScenes lidarseg train split.
    frequencies=(
        0.0133,
        0.0096,
        0.0001,
        0.0045,
        0.0393,
        0.0016,
        0.0004,
        0.0021,
        0.0007,
        0.0051,
        0.0166,
        0.3828,
        0.0103,
        0.0850,
        0.0848,
        0.2119,
        0.1318,
    ),
    thing_ids=tuple(range(1, 11)),
    min_points=15,
)
