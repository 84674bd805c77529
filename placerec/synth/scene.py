"""The warehouse's parameters and what every sensor of it shares: :class:`SceneConfig` (the aisles,
shelves, sweeps and camera, in metres), the query days, the seeded random streams and the boxes on the
shelves each day (so the camera images of :mod:`placerec.synth.warehouse` and the LiDAR sweeps of
:mod:`placerec.synth.sensors` see the same boxes)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from placerec.core.errors import OptionError
from placerec.data.grid import FOOT, Grid

AXES = {"x": 0, "y": 1, "z": 2}


QUERIES = ("robot", "grid")  # the held-out days: robot revisits, or the grid poses again (near-duplicates)
DRIVES = ("aisle", "uniform")  # the unlabelled images' poses


@dataclass(frozen=True)
class SceneConfig:
    """Parameters of the scene, the sweeps and the camera (lengths in metres).

    The defaults reproduce the thesis's aisle: 6 ft x 73 ft on a 1 ft grid (6 x 73 = 438
    cells), 17 sections along the aisle.
    """

    aisles: int = 1
    cols: int = 6  # grid columns across the aisle (1 ft each)
    rows: int = 73  # grid rows along the aisle (1 ft each)
    sections: int = 17
    shelf_depth: float = 3 * FOOT
    shelf_height: float = 4.6
    ceiling_height: float = 6.5
    camera_height: float = 0.6
    end_gap: float = 3.0  # cross-aisle space between the shelves' ends and the end walls
    side_gap: float = 4.0  # space behind the outer shelves to the far walls
    bay_length: float = 9 * FOOT
    beam_levels: tuple[float, ...] = (0.12, 1.45, 2.8, 4.1)
    light_spacing: float = 3.0
    camera: str = "fisheye"
    size: int = 256
    seed: int = 0
    box_change: float = 0.2  # share of box slots that change between sweeps
    lights_off: float = 0.15  # chance that a light is off in a sweep
    pose_sigma: float = 0.03  # metres
    heading_sigma: float = 2.0  # degrees
    exposure: float = 0.15  # max relative exposure change between sweeps
    white_balance: float = 0.06
    noise: float = 2.0  # sensor noise, grey levels
    occluders: float = 0.0  # chance of a person or forklift in an image
    motion_blur: float = 0.0  # chance of motion blur in an image
    # Held-out queries (split=test). "robot" (the default): how a robot revisits the aisle on later days, at
    # poses the references never had; "grid": the old held-out sweeps, the grid poses again within
    # pose_sigma / heading_sigma, which measure near-duplicate matching (an untrained network wins them).
    # Values chosen for realism, not tuned to any method (docs/RESULTS.md §1 says why each):
    queries: str = "robot"
    query_count: int = 0  # robot queries per held-out day (0: as many as the grid has points)
    query_turns: float = 0.15  # share of queries taken while turning in place or at an aisle end (any heading)
    query_yaw_sigma: float = 8.0  # deg: heading wobble about the aisle direction while driving a lane
    query_tilt: float = 1.5  # deg (sigma, clipped at 3): camera tilt from the suspension and uneven floor
    query_height: float = 0.02  # m (sigma, clipped at 0.05): camera height change from load and suspension
    query_exposure: float = 0.3  # max relative auto-exposure / gain change per image, on top of the day's
    query_white_balance: float = 0.1  # max relative white-balance change per image, per channel
    query_light_bank: float = 0.25  # share of an aisle's lights switched off in one bank on each query day
    query_occluders: float = 0.3  # chance of a person or forklift in a query image
    query_motion_blur: float = 0.2  # chance of motion blur in a query image (the robot drives at ~1 m/s)
    query_noise: float = 4.0  # sensor noise of query images, grey levels (sigma; references: ``noise``)
    drives: str = "aisle"  # unlabelled poses: "aisle" (driving along the aisle) or "uniform" (any pose)
    drive_yaw_sigma: float = 4.0  # degrees, yaw noise about the aisle direction ("aisle" drives)
    drive_turns: float = 0.1  # share of unlabelled images taken while turning ("aisle" drives)
    # continuous drives with wheel odometry (sequences/, for tracking)
    drive_speed: float = 1.0  # m/s along the path
    drive_rate: float = 10.0  # frames per second
    drive_turn_rate: float = 90.0  # deg/s, the most the robot turns
    drive_speed_jitter: float = 0.0  # relative speed changes (sigma of a smooth random factor; 0: steady)
    odom_scale_sigma: float = 0.02  # per drive, relative error of the wheel-measured distance (sigma)
    odom_noise: float = 0.01  # metres of random error per metre travelled (sigma, per frame sqrt(ds))
    odom_yaw_bias: float = 0.5  # deg of heading drift per metre travelled (sign random per drive)
    odom_yaw_noise: float = 0.2  # deg of heading noise per frame (sigma)
    kidnaps: int = 1  # times per drive the robot is carried elsewhere (odometry sees no motion)
    # other sensors (placerec.synth.sensors), written for the labelled sweeps and the drives
    sensors: str = "camera"  # comma list of camera, uwb, mmwave, lidar
    uwb_anchors: int = 28  # anchors under the ceiling (slots 0..27 of the 32-value range vector)
    uwb_anchor_height: float = 3.0  # metres (a 3 m lab ceiling; at this scene's 6.5 m the height swamps the range)
    uwb_best: int = 4  # readings reported per sample (the shortest); the rest are missing
    uwb_height: float = 0.8  # metres, tag (and 60 GHz receiver) height on the robot
    uwb_noise: float = 0.10  # metres, range noise (sigma)
    uwb_multipath: float = 0.3  # metres, mean of the positive bias when a shelf blocks the line of sight
    uwb_dropout: float = 0.05  # chance that one of the reported readings is lost
    mmwave_anchors: int = 10  # 60 GHz access points on the walls
    mmwave_p0: float = -40.0  # dBm at 1 m
    mmwave_exponent: float = 2.0  # path-loss exponent
    mmwave_shelf_loss: float = 12.0  # dB per shelf unit crossed
    mmwave_shadowing: float = 4.0  # dB, amplitude of each anchor's fixed shadowing field
    mmwave_noise: float = 2.0  # dB per sample (sigma)
    mmwave_floor: float = -85.0  # dBm, readings below are missing
    # radio day effects (issue #44; placerec.synth.sensors.RADIO_DAY_REASONS says why each value)
    radio_outage: float = 0.05  # chance that an anchor (UWB or 60 GHz) is down for a whole day
    radio_blocking: float = 0.1  # chance that a person or a forklift blocks one link of one reading
    uwb_body_bias: float = 0.3  # metres, mean positive bias of a UWB range through a body (exponential)
    mmwave_body_loss: float = 15.0  # dB lost at 60 GHz through a body
    mmwave_day_shadowing: float = 3.0  # dB, amplitude of a second shadowing field drawn anew each day
    lidar_bins: int = 360  # azimuth bins per channel (a VLP-16 at 10 Hz gives about 1800: --lidar-bins 1800)
    lidar_height: float = 1.0  # metres
    lidar_noise: float = 0.02  # metres, range noise (sigma)
    lidar_max_range: float = 100.0  # metres
    lidar_dropout: float = 0.02  # chance that a return is lost

    def __post_init__(self) -> None:
        # the choices that name a kind of data set, refused before anything is written
        if self.queries not in QUERIES:
            raise OptionError(f"--queries must be one of {', '.join(QUERIES)}, got {self.queries!r}")
        if self.drives not in DRIVES:
            raise OptionError(f"--drives must be one of {', '.join(DRIVES)}, got {self.drives!r}")

    @property
    def width(self) -> float:
        return self.cols * FOOT

    @property
    def length(self) -> float:
        return self.rows * FOOT

    @property
    def pitch(self) -> float:
        return self.width + 2 * self.shelf_depth

    def grid(self) -> Grid:
        """The cell grid (1 ft at the origin), ix counted across all aisles: the cells any manifest's x,y
        give (ids ``"ix_iy"``, :func:`placerec.data.grid.cell_id`)."""
        return Grid(cell_size=FOOT, origin=(0.0, 0.0))

    @property
    def ppm(self) -> float:
        """Texture pixels per metre, scaled with the output size."""
        return max(16.0, 0.25 * self.size)


QUERY_DAY = 2000  # day ids of the held-out query days: QUERY_DAY + sweep (unlabelled drives use 1000 + i)




def is_query_day(cfg: SceneConfig, sweep: int) -> bool:
    """A held-out day of robot queries (its lights lose a bank: :func:`lights_on`)."""
    return cfg.queries == "robot" and sweep >= QUERY_DAY


def seeded_rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng([abs(int(k)) for k in keys])


BOX_COLOURS = [(60, 110, 165), (70, 125, 180), (55, 95, 140), (80, 140, 190), (200, 200, 205),
               (150, 90, 40), (60, 140, 60), (40, 40, 150), (170, 170, 60), (90, 90, 90)]  # BGR


def _box_slots(cfg: SceneConfig, aisle: int, face: int) -> list[tuple[float, float, float, float, int, int]]:
    """Persistent box slots of one shelf face: (y0, y1, z0, height, colour index, slot id)."""
    rng = seeded_rng(cfg.seed, 11, aisle, face)
    slots = []
    levels = cfg.beam_levels
    sid = 0
    for li, z0 in enumerate(levels):
        top = levels[li + 1] if li + 1 < len(levels) else cfg.shelf_height
        room = top - z0 - 0.12
        y = 0.05
        while y < cfg.length - 0.3:
            w = float(rng.uniform(0.3, 1.1))
            h = float(rng.uniform(0.35, 1.0)) * room
            slots.append((y, min(y + w, cfg.length), z0 + 0.1, h, int(rng.integers(len(BOX_COLOURS))), sid))
            sid += 1
            y += w + float(rng.uniform(0.02, 0.25))
    return slots


def day_boxes(cfg: SceneConfig, aisle: int, face: int, sweep: int) -> list[tuple[float, float, float, float, int, int]]:
    """The boxes on one shelf face on the day ``sweep``: (y0, y1, z0, height, colour index, slot id).
    A share ``box_change`` of the slots changes each day after the first: emptied, or another box."""
    out = []
    for y0_, y1_, zb, h, ci, sid in _box_slots(cfg, aisle, face):
        r = seeded_rng(cfg.seed, 13, aisle, face, sid, sweep)
        if sweep > 0 and r.random() < cfg.box_change:  # changed today: gone, or another box
            if r.random() < 0.5:
                continue
            ci = int(r.integers(len(BOX_COLOURS)))
            h = h * float(r.uniform(0.6, 1.2))
            y0_ = y0_ + float(r.uniform(-0.1, 0.1))
        out.append((y0_, y1_, zb, h, ci, sid))
    return out
