"""Configuration of the synthetic bin-picking generator (typed dataclasses, YAML/dict friendly).

Every sensor effect of :class:`DepthNoiseConfig` has its own switch so studies can turn
effects on one at a time; ``SynthConfig.noise_free()`` turns them all off. ``SynthConfig.sensor``
picks the depth-sensor model (``SENSORS``, docs/sensors.md): ``basic`` (DepthNoiseConfig alone),
``kinect`` (structured light, :class:`KinectConfig`), ``stereo`` (active stereo,
:class:`StereoConfig`), ``tof`` (time of flight, :class:`TofConfig`) or ``mixed`` (one of the
three per view, drawn by their ``weight``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ...errors import ConfigError
from ...yamlio import read_yaml_mapping


@dataclass
class DepthNoiseConfig:
    """Depth sensor model, applied in this order (each effect switchable):

    1. ``axial``: additive Gaussian noise along the ray, ``sigma(z) = axial_a + axial_b (z - axial_z0)^2``
       (m). Defaults are the Kinect v1 fit of Nguyen, Izadi & Lovell (3DIMPVT 2012):
       sigma = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2, i.e. 1.2 mm at 0.4 m, 1.5 mm at 0.8 m, 2.2 mm at 1.2 m.
    2. ``disparity_quant``: a triangulating sensor measures disparity, so depth comes in steps
       that grow with z^2: inverse depth is rounded to multiples of ``disparity_step`` (1/m),
       step(z) = disparity_step * z^2 (defaults: 2.9 mm at 1 m, 0.46 mm at 0.4 m, Kinect-like
       1/8 px disparity at f = 580 px, baseline 7.5 cm).
    3. ``grazing``: pixels whose surface normal is more than ``grazing_max_deg`` from the
       viewing ray return nothing (the projected pattern is too stretched).
    4. ``edge_dropout``: pixels within ``edge_width_px`` of a depth jump larger than
       ``edge_jump_m`` are dropped with probability ``edge_p`` (mixed pixels / shadowing at
       object silhouettes).
    5. ``holes``: ``holes_per_mpx`` random elliptical holes per megapixel (Poisson), radii
       uniform in ``holes_radius_px``; plus isolated pixel dropouts with probability ``pixel_dropout_p``.
    6. ``range``: depth outside [min_range_m, max_range_m] is missing.
    Finally the writer's storage quantisation (``depth_scale_mm`` units, uint16) always applies
    (0.1 mm, YCB-V convention), in memory too, so disk and memory frames are identical.
    """

    axial: bool = True
    axial_a: float = 0.0012
    axial_b: float = 0.0019
    axial_z0: float = 0.4
    disparity_quant: bool = True
    disparity_step: float = 0.0029
    grazing: bool = True
    grazing_max_deg: float = 80.0
    edge_dropout: bool = True
    edge_jump_m: float = 0.01
    edge_width_px: int = 1
    edge_p: float = 0.5
    holes: bool = True
    holes_per_mpx: float = 15.0
    holes_radius_px: tuple[float, float] = (1.5, 6.0)
    pixel_dropout_p: float = 0.002
    range_limits: bool = True
    min_range_m: float = 0.25
    max_range_m: float = 6.0

    def sigma(self, z):
        """Axial noise standard deviation (m) at depth z (m); 0 when axial noise is off."""
        if not self.axial:
            return 0.0 * z
        return self.axial_a + self.axial_b * (z - self.axial_z0) ** 2

    def all_off(self) -> "DepthNoiseConfig":
        return dataclasses.replace(self, axial=False, disparity_quant=False, grazing=False, edge_dropout=False,
                                   holes=False, range_limits=False)


SENSORS = ("basic", "kinect", "stereo", "tof", "mixed")


@dataclass
class KinectConfig:
    """Structured light (Kinect v1 / PrimeSense, the YCB-Video sensor): :class:`DepthNoiseConfig`
    (axial noise, grazing, silhouette dropout, holes, range; its disparity quantisation of
    ``disparity_step * z^2`` only with ``disparity_quant``) plus

    1. ``flying``: pixels within 1 px of a depth jump larger than ``flying_jump_m`` get, with
       probability ``flying_p``, a depth uniformly between the near and the far side (the
       correlation window straddles both surfaces).
    2. ``shadow``: the projector sits ``projector_x_m`` along the camera's x axis; surfaces the
       pattern cannot reach (occluded from the projector by a nearer one) return nothing: a band
       of about ``f * |b| * (1/z_near - 1/z_far)`` px beside each object on the far side.
    3. ``dark``: IR-dark surfaces return nothing: a pixel of albedo a (0..1, the grey level of its
       surface colour) is missing with probability 1 at ``a <= dark_lo``, 0 at ``a >= dark_hi``,
       linear between.
    4. ``edge_decay``: besides the basic model's 1-px silhouette dropout (its ``edge_p`` scaled
       by ``silhouette_scale``), missing depth reaches
       several px from a depth jump larger than ``flying_jump_m`` (the correlation window does
       not fit there): a pixel d px from the jump is missing with probability
       ``edge_decay_p * exp(-(d - 1) / edge_decay_px)``.
    5. ``misregistration_px``: the depth image, registered to the colour camera by the driver,
       lands shifted against it by a per-view offset uniform in [-m, m] px in x and y (nearest
       pixel), so silhouettes in depth and colour (and the masks) disagree by up to m px.
    6. ``output_step_m``: the driver writes depth in these steps (whole millimetres; 0 = off).

    Defaults fitted to the real YCB-Video dev frames (docs/sensors.md): they show whole-mm
    steps at every depth and no z^2 disparity lattice (the driver interpolates), so
    ``disparity_quant`` is off and ``output_step_m`` 1 mm.
    """

    weight: float = 1.0
    disparity_quant: bool = False
    output_step_m: float = 0.001
    flying: bool = True
    flying_jump_m: float = 0.02
    flying_p: float = 0.3
    shadow: bool = True
    projector_x_m: float = 0.075
    dark: bool = True
    dark_lo: float = 0.04
    dark_hi: float = 0.12
    silhouette_scale: float = 0.4
    edge_decay: bool = True
    edge_decay_p: float = 0.15
    edge_decay_px: float = 4.0
    misregistration_px: float = 1.5


@dataclass
class StereoConfig:
    """Active stereo (RealSense D4xx-like): depth from the disparity between two IR cameras
    ``baseline_m`` apart (the second at +x), helped by a projected pattern.

    1. disparity noise: ``d = f b / z`` gets N(0, ``disparity_sigma_px``^2) and is rounded to
       ``subpixel`` px, so sigma_z = z^2 sigma_d / (f b) and the depth steps grow with z^2.
    2. ``fatten_px``: block matching fattens near surfaces: a pixel within ``fatten_px`` of a
       nearer surface (more than ``fatten_jump_m`` nearer) takes the nearer depth.
    3. ``occlusion``: pixels the second camera cannot see (left-right check) are missing.
    4. ``textureless``: matching fails where the image has no texture (grey std over a
       ``texture_win_px`` window below ``texture_min`` levels) and the pattern is weak: the
       projector (at ``projector_x_m``) cannot reach the pixel, or its strength
       ``albedo * cos(incidence) / z^2`` is below ``pattern_min``.
    5. depth outside [``min_range_m``, ``max_range_m``] is missing. The ``basic`` model's
       grazing, holes and isolated dropouts apply as well.
    """

    weight: float = 1.0
    baseline_m: float = 0.05
    disparity_sigma_px: float = 0.08
    subpixel: float = 1.0 / 32.0
    fatten_px: int = 2
    fatten_jump_m: float = 0.01
    occlusion: bool = True
    textureless: bool = True
    texture_win_px: int = 7
    texture_min: float = 3.0
    projector_x_m: float = 0.025
    pattern_min: float = 0.06
    min_range_m: float = 0.2
    max_range_m: float = 4.0


@dataclass
class TofConfig:
    """Time of flight (continuous-wave, Azure-Kinect / Kinect v2-like).

    1. intensity-dependent noise: the returned amplitude is ``A = albedo * cos(incidence) / z^2``
       (1 for a white frontal surface at 1 m); sigma = ``sigma_ref_m / sqrt(A)`` capped at
       ``sigma_max_m``; pixels with ``A < amp_min`` return nothing.
    2. ``multipath``: light bounced off a second surface lengthens the path in concave corners:
       the concavity ``c = (mean of 1/z over a (2 r + 1)^2 window) / (1/z) - 1`` (0 on any plane,
       > 0 where the surroundings are nearer, as in a corner) adds ``multipath_gain * z * c``
       (at most ``multipath_max_m``), with r = ``multipath_radius_px``; not within r of a depth
       jump larger than ``flying_jump_m`` (occlusion edges are not corners).
    3. ``flying``: as :class:`KinectConfig` (pixel footprints straddling an edge average both
       returns), probability ``flying_p``.
    4. depth outside [``min_range_m``, ``max_range_m``] is missing; the ``basic`` model's grazing,
       holes and isolated dropouts apply as well.
    """

    weight: float = 1.0
    sigma_ref_m: float = 0.0015
    sigma_max_m: float = 0.03
    amp_min: float = 0.01
    multipath: bool = True
    multipath_gain: float = 0.5
    multipath_radius_px: int = 6
    multipath_max_m: float = 0.03
    flying: bool = True
    flying_jump_m: float = 0.02
    flying_p: float = 0.6
    min_range_m: float = 0.25
    max_range_m: float = 5.0


@dataclass
class CameraConfig:
    """Camera placement and intrinsics.

    The camera looks at a target point on the bin floor (bin centre + uniform jitter of
    ``target_jitter_m`` in x/y; the table's centre in a cell without a bin) from ``distance_m``
    away, tilted ``min_tilt_deg`` to ``max_tilt_deg`` from vertical (uniform over that band of
    the sphere), rolled uniformly in ``roll_deg`` about its optical axis. Roll 0 puts image up
    along base +x; with ``level_roll`` it puts image up along base +z instead (a level horizon,
    as a person holds a camera over a table; views within 1 deg of vertical keep base +x). Focal length is
    uniform in ``fx_range`` at a 640 px wide image (scaled to ``width``), fy = fx (1 + N(0, aspect_jitter)),
    principal point = image centre + N(0, pp_jitter_px)."""

    width: int = 640
    height: int = 480
    fx_range: tuple[float, float] = (550.0, 650.0)
    aspect_jitter: float = 0.003
    pp_jitter_px: float = 4.0
    distance_m: tuple[float, float] = (0.4, 1.2)
    max_tilt_deg: float = 20.0
    roll_deg: tuple[float, float] = (-180.0, 180.0)
    target_jitter_m: float = 0.05
    min_tilt_deg: float = 0.0
    level_roll: bool = False


@dataclass
class PhysicsConfig:
    """pybullet drop. Parts spawn above the bin at random orientations, staggered in height,
    and fall under gravity until all are at rest (or ``max_steps``). Bodies collide as convex
    hulls of their meshes (exact for resting on flat faces; conservative in piles: hulls
    cannot interpenetrate, so the real, concave parts never overlap more than
    ``max_penetration_m``, which is checked on the true meshes after settling)."""

    time_step: float = 1.0 / 240.0  # at 120 Hz heavy piles pushed parts up to 10 mm into the floor
    max_steps: int = 1200
    min_steps: int = 120
    rest_lin_vel: float = 0.005
    rest_ang_vel: float = 0.05
    friction: float = 0.6
    restitution: float = 0.05
    density: float = 2700.0
    spawn_gap_m: float = 0.02
    max_penetration_m: float = 0.003
    retries: int = 3


@dataclass
class RgbConfig:
    """Colour image: per-part base colour (ObjectModel.color, jittered per instance by
    ``color_jitter``), Lambertian shading ``albedo * (ambient + diffuse * max(0, n.l))`` with a
    random light direction within ``light_cone_deg`` of the vertical, per-frame brightness
    jitter, zero-mean uniform pixel noise of std ``noise_std`` (8-bit levels)."""

    ambient: float = 0.35
    diffuse: float = 0.65
    light_cone_deg: float = 45.0
    color_jitter: float = 0.08
    brightness_jitter: float = 0.1
    noise_std: float = 3.0
    bin_color: tuple[int, int, int] = (70, 90, 120)
    table_color: tuple[int, int, int] = (150, 140, 125)
    background_color: tuple[int, int, int] = (40, 40, 40)


@dataclass
class LookConfig:
    """Randomised look (domain randomisation), drawn per pile (colours) and per view (the rest).
    ``enabled=False`` (default) keeps the fixed look of :class:`RgbConfig` and :class:`DepthNoiseConfig`.

    Colours: each part instance gets a random colour (uniform hue, saturation in ``saturation``,
    value in ``value``) with probability ``p_random_part_color``, else its model colour; bin,
    table and background colours are random (value in ``value``). Materials: Blinn-Phong
    specular strength in ``specular`` and exponent in ``shininess`` per part; albedo texture:
    a smooth multiplicative noise field of relative amplitude up to ``texture``. Lighting:
    1..``max_lights`` lights within ``light_cone_deg`` of vertical, ambient and diffuse gains
    in their ranges, pixel noise std in ``noise_std`` (8-bit levels). Depth sensor: axial
    sigma scaled by a factor in ``depth_noise_scale``, hole density and isolated dropouts by
    a factor in ``dropout_scale``, silhouette dropout probability in ``edge_p``, grazing cut-off
    in ``grazing_max_deg``. Ranges are (low, high), uniform.
    """

    enabled: bool = False
    p_random_part_color: float = 0.8
    saturation: tuple[float, float] = (0.0, 0.9)
    value: tuple[float, float] = (25.0, 245.0)
    specular: tuple[float, float] = (0.0, 0.6)
    shininess: tuple[float, float] = (4.0, 60.0)
    texture: float = 0.25
    max_lights: int = 2
    light_cone_deg: float = 70.0
    ambient: tuple[float, float] = (0.1, 0.6)
    diffuse: tuple[float, float] = (0.3, 1.0)
    noise_std: tuple[float, float] = (0.5, 8.0)
    depth_noise_scale: tuple[float, float] = (0.3, 2.5)
    dropout_scale: tuple[float, float] = (0.0, 3.0)
    edge_p: tuple[float, float] = (0.1, 0.9)
    grazing_max_deg: tuple[float, float] = (70.0, 88.0)

    def validate(self) -> "LookConfig":
        for name in ("saturation", "value", "specular", "shininess", "ambient", "diffuse", "noise_std",
                     "depth_noise_scale", "dropout_scale", "edge_p", "grazing_max_deg"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ConfigError(f"look.{name}: need 0 <= low <= high, got ({lo}, {hi})")
        if not 0 <= self.p_random_part_color <= 1:
            raise ConfigError(f"look.p_random_part_color must be in [0, 1], got {self.p_random_part_color}")
        if self.max_lights < 1:
            raise ConfigError(f"look.max_lights must be >= 1, got {self.max_lights}")
        if self.value[1] > 255 or self.saturation[1] > 1 or self.edge_p[1] > 1:
            raise ConfigError("look: value <= 255, saturation <= 1 and edge_p <= 1 expected")
        return self


LAYOUTS = ("pile", "upright")


@dataclass
class UprightConfig:
    """The ``upright`` layout (:mod:`cellpose6d.data.synth.upright`): parts stand apart on the
    support (the bin floor, or the table top in a cell without a bin), each in one of its
    quasi-static stable poses on a plane (``trimesh.poses.compute_stable_poses``: the convex
    hull's faces the centre of mass rolls to, with the probability of landing on each when
    dropped at a uniformly random orientation), drawn by that probability, at a uniformly random
    yaw and position. Poses less likely than ``min_probability`` are left out (the rest
    renormalised). Parts touch the plane at their lowest vertex and do not overlap: their
    footprints (the convex hull of the mesh projected onto the plane) keep ``gap_m`` apart and
    ``margin_m`` inside the support (the bin's inner walls or the table's edge), and within the
    centred ``area_m`` (length x, width y, m) of it when given (a cluster of parts on a large
    table, as in table-top datasets; None: the whole support); a part gets
    ``attempts`` random positions, and is left out when none is free (a crowded support holds
    fewer than the drawn number of parts). Nothing leans on or stands on anything else."""

    min_probability: float = 0.0
    gap_m: float = 0.005
    margin_m: float = 0.01
    area_m: tuple[float, float] | None = None
    attempts: int = 40

    def validate(self) -> "UprightConfig":
        if not 0 <= self.min_probability < 1:
            raise ConfigError(f"upright.min_probability must be in [0, 1), got {self.min_probability}")
        if not 0 <= self.gap_m <= 0.5 or not 0 <= self.margin_m <= 0.5:
            raise ConfigError(f"upright.gap_m and margin_m: need 0..0.5 m, got {self.gap_m}, {self.margin_m}")
        if self.area_m is not None and (len(self.area_m) != 2 or not all(0 < a <= 10 for a in self.area_m)):
            raise ConfigError(f"upright.area_m: expected (length, width) in (0, 10] m or None, got {self.area_m}")
        if not isinstance(self.attempts, (int,)) or isinstance(self.attempts, bool) or not 1 <= self.attempts <= 10000:
            raise ConfigError(f"upright.attempts must be an integer in [1, 10000], got {self.attempts!r}")
        return self


DISTRACTOR_KINDS = ("box", "plate", "cylinder", "sphere", "capsule", "hull")


@dataclass
class DistractorConfig:
    """Objects that are not in the library (packaging, foreign parts, tools), dropped into the
    bin with the parts (:mod:`cellpose6d.data.synth.distractors`): ``count`` per pile uniform
    in (low, high), default (0, 0) = none; each of a kind uniform in ``kinds``
    (``DISTRACTOR_KINDS``) with its largest extent uniform in ``size_m`` (m). They occlude the
    parts but are not ground-truth instances."""

    count: tuple[int, int] = (0, 0)
    size_m: tuple[float, float] = (0.02, 0.2)
    kinds: tuple[str, ...] = DISTRACTOR_KINDS

    def validate(self) -> "DistractorConfig":
        lo, hi = self.count
        if not 0 <= lo <= hi <= 64:
            raise ConfigError(f"distractors.count: need 0 <= low <= high <= 64, got ({lo}, {hi})")
        if not 0.005 <= self.size_m[0] <= self.size_m[1] <= 1.0:
            raise ConfigError(f"distractors.size_m: need 0.005 <= low <= high <= 1.0 m, got {self.size_m}")
        bad = [k for k in self.kinds if k not in DISTRACTOR_KINDS]
        if bad or not self.kinds:
            raise ConfigError(f"distractors.kinds: expected a non-empty subset of {', '.join(DISTRACTOR_KINDS)}, "
                              f"got {list(self.kinds)}")
        return self


@dataclass
class SynthConfig:
    """Whole generator config. ``views_per_scene`` camera views are rendered of each dropped
    pile (one BOP scene folder per pile); parts per pile uniform in [min_parts, max_parts],
    drawn from the library with replacement, or, with probability ``same_class_p``, all of one
    library object (a bin of one part, the common case in a cell: touching parts of one class).
    ``depth_scale_mm``: written depth unit.
    ``look``: randomised colours, materials, lights and sensor strength (off by default;
    :meth:`randomised` turns it on together with wider camera ranges). ``sensor``: the depth
    sensor model (``SENSORS``; ``basic`` by default, ``mixed`` in :meth:`randomised`).
    ``distractors``: objects not in the library in the pile (:class:`DistractorConfig`; none by
    default and in :meth:`randomised`; :meth:`with_distractors` and :meth:`distractor_look`
    switch them on). ``layout``: how the parts are laid out (``LAYOUTS``): ``pile`` (default) drops
    them into the bin with physics (:class:`PhysicsConfig`); ``upright`` stands them apart in
    stable resting poses (:class:`UprightConfig`, :meth:`tabletop` with table-top cameras)."""

    min_parts: int = 1
    max_parts: int = 8
    views_per_scene: int = 4
    camera: CameraConfig = field(default_factory=CameraConfig)
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    rgb: RgbConfig = field(default_factory=RgbConfig)
    look: LookConfig = field(default_factory=LookConfig)
    sensor: str = "basic"
    kinect: KinectConfig = field(default_factory=KinectConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    tof: TofConfig = field(default_factory=TofConfig)
    distractors: DistractorConfig = field(default_factory=DistractorConfig)
    layout: str = "pile"
    upright: UprightConfig = field(default_factory=UprightConfig)
    same_class_p: float = 0.0
    rgb_enabled: bool = True
    depth_scale_mm: float = 0.1
    split: str = "train_synth"
    png_compression: int = 1
    rgb_ext: str = ".jpg"  # BOP train_pbr convention (JPEG q95, ~50x faster to encode than PNG); ".png" = lossless

    def validate(self) -> "SynthConfig":
        if not 1 <= self.min_parts <= self.max_parts:
            raise ConfigError(f"parts per scene: need 1 <= min_parts <= max_parts, got {self.min_parts}..{self.max_parts}")
        if not 0.0 <= self.same_class_p <= 1.0:
            raise ConfigError(f"same_class_p is a probability, need 0 <= same_class_p <= 1, got {self.same_class_p}")
        if self.views_per_scene < 1:
            raise ConfigError(f"views_per_scene must be >= 1, got {self.views_per_scene}")
        c = self.camera
        if c.width < 8 or c.height < 8:
            raise ConfigError(f"image size {c.width}x{c.height} too small; expected at least 8x8")
        if not 0 < c.distance_m[0] <= c.distance_m[1]:
            raise ConfigError(f"camera distance range must be positive and ordered, got {c.distance_m}")
        if not 0 <= c.min_tilt_deg <= c.max_tilt_deg <= 90:
            raise ConfigError(f"camera tilt: need 0 <= min_tilt_deg <= max_tilt_deg <= 90, got "
                              f"{c.min_tilt_deg}..{c.max_tilt_deg}")
        if self.layout not in LAYOUTS:
            raise ConfigError(f"layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if not 0 < c.fx_range[0] <= c.fx_range[1]:
            raise ConfigError(f"fx_range must be positive and ordered, got {c.fx_range}")
        if self.rgb_ext not in (".jpg", ".png"):
            raise ConfigError(f"rgb_ext must be '.jpg' or '.png', got {self.rgb_ext!r}")
        if self.depth_scale_mm <= 0:
            raise ConfigError(f"depth_scale_mm must be > 0, got {self.depth_scale_mm}")
        if self.camera.distance_m[1] * 1000.0 / self.depth_scale_mm > 65535 * 0.9:
            raise ConfigError(f"depth_scale_mm {self.depth_scale_mm} cannot store depths up to "
                              f"{self.camera.distance_m[1]} m in uint16")
        if self.sensor not in SENSORS:
            raise ConfigError(f"sensor must be one of {', '.join(SENSORS)}, got {self.sensor!r}")
        if self.sensor == "mixed" and not any(m.weight > 0 for m in (self.kinect, self.stereo, self.tof)):
            raise ConfigError("sensor 'mixed' needs a positive weight for at least one of kinect, stereo, tof")
        if min(self.kinect.weight, self.stereo.weight, self.tof.weight) < 0:
            raise ConfigError("sensor weights (kinect/stereo/tof .weight) must be >= 0")
        if not 0 <= self.kinect.dark_lo < self.kinect.dark_hi <= 1:
            raise ConfigError(f"kinect: need 0 <= dark_lo < dark_hi <= 1, got {self.kinect.dark_lo}, {self.kinect.dark_hi}")
        if self.stereo.baseline_m <= 0 or self.stereo.subpixel < 0 or self.stereo.disparity_sigma_px < 0:
            raise ConfigError("stereo: baseline_m > 0, subpixel >= 0 and disparity_sigma_px >= 0 expected")
        if self.tof.sigma_ref_m < 0 or self.tof.multipath_radius_px < 1 or self.tof.amp_min < 0:
            raise ConfigError("tof: sigma_ref_m >= 0, amp_min >= 0 and multipath_radius_px >= 1 expected")
        self.look.validate()
        self.distractors.validate()
        self.upright.validate()
        return self

    @classmethod
    def randomised(cls, **kw: Any) -> "SynthConfig":
        """Training preset: randomised look, focal lengths 480-720 px (at 640 px width), camera
        0.35-1.3 m from the bin floor tilted up to 30 deg, piles of 1-12 parts, the ``mixed``
        depth sensor."""
        cam = CameraConfig(fx_range=(480.0, 720.0), distance_m=(0.35, 1.3), max_tilt_deg=30.0, pp_jitter_px=10.0)
        base: dict[str, Any] = dict(camera=cam, look=LookConfig(enabled=True), max_parts=12, sensor="mixed")
        base.update(kw)
        return cls(**base).validate()

    @classmethod
    def tabletop(cls, **kw: Any) -> "SynthConfig":
        """Table-top preset: the ``upright`` layout seen the way table-top datasets are filmed
        (YCB-Video-like): parts within 0.5 x 0.4 m of the support's centre, camera 0.5-1.5 m
        from it, 20-70 deg from vertical, level horizon rolled within +-15 deg; the default look
        and sensor (``kw`` overrides any field)."""
        cam = CameraConfig(distance_m=(0.5, 1.5), min_tilt_deg=20.0, max_tilt_deg=70.0, level_roll=True,
                           roll_deg=(-15.0, 15.0), target_jitter_m=0.05)
        base: dict[str, Any] = dict(camera=cam, layout="upright", upright=UprightConfig(area_m=(0.5, 0.4)))
        base.update(kw)
        return cls(**base).validate()

    def with_distractors(self, count: tuple[int, int] = (1, 4), **kw: Any) -> "SynthConfig":
        """This config with ``count`` (low, high) distractors per pile; ``kw``: other
        :class:`DistractorConfig` fields."""
        return dataclasses.replace(self, distractors=DistractorConfig(count=tuple(count), **kw)).validate()

    @classmethod
    def distractor_look(cls, count: tuple[int, int] = (1, 4)) -> "SynthConfig":
        """Benchmark look: :meth:`randomised` with ``count`` distractors per pile."""
        return cls.randomised().with_distractors(count)

    def noise_free(self) -> "SynthConfig":
        return dataclasses.replace(self, noise=self.noise.all_off())

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def updated_from_yaml(self, path: str | Path) -> "SynthConfig":
        """This config with the fields of a YAML file (safe_load) on top, field by field (a
        sub-mapping such as ``camera`` replaces only the keys it names)."""
        d = read_yaml_mapping(path, "synth config")
        base = self.to_dict()
        for k, v in d.items():
            base[k] = {**base[k], **v} if isinstance(base.get(k), dict) and isinstance(v, dict) else v
        return SynthConfig.from_dict(base)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SynthConfig":
        """From a (YAML) mapping; unknown keys raise ConfigError."""
        subs = {"camera": CameraConfig, "noise": DepthNoiseConfig, "physics": PhysicsConfig, "rgb": RgbConfig,
                "look": LookConfig, "distractors": DistractorConfig, "kinect": KinectConfig, "stereo": StereoConfig,
                "tof": TofConfig, "upright": UprightConfig}
        if not isinstance(d, dict):
            raise ConfigError(f"synth config: expected a mapping, got {type(d).__name__}")
        kw: dict[str, Any] = {}
        names = {f.name for f in dataclasses.fields(cls)}
        for k, v in d.items():
            if k not in names:
                raise ConfigError(f"synth config: unknown key {k!r} (known: {sorted(names)})")
            if k in subs:
                sub_names = {f.name for f in dataclasses.fields(subs[k])}
                bad = set(v or {}) - sub_names
                if bad:
                    raise ConfigError(f"synth config: unknown key(s) {sorted(bad)} in {k!r} (known: {sorted(sub_names)})")
                v = subs[k](**{kk: tuple(vv) if isinstance(vv, list) else vv for kk, vv in (v or {}).items()})
            kw[k] = v
        return cls(**kw).validate()


def heldout_look_config() -> SynthConfig:
    """A look outside the ranges of :meth:`SynthConfig.randomised` (the learned stages'
    training looks), for held-out checks: longer focal lengths (740-800 px), a farther
    camera (1.3-1.5 m) tilted up to 35 deg, stronger sensor noise (axial x2.5-3.5) and more
    dropouts (x3-5), brighter light with stronger highlights, more pixel noise."""
    cam = CameraConfig(fx_range=(740.0, 800.0), distance_m=(1.3, 1.5), max_tilt_deg=35.0, pp_jitter_px=12.0)
    look = LookConfig(enabled=True, p_random_part_color=1.0, specular=(0.6, 0.9), shininess=(60.0, 120.0),
                      ambient=(0.6, 0.8), diffuse=(0.9, 1.2), noise_std=(8.0, 12.0),
                      depth_noise_scale=(2.5, 3.5), dropout_scale=(3.0, 5.0), edge_p=(0.9, 1.0), texture=0.35)
    return SynthConfig(camera=cam, look=look, max_parts=12).validate()


def look_config(look: str) -> SynthConfig:
    """The SynthConfig of a named look: ``default`` (``SynthConfig()``), ``randomised``
    (:meth:`SynthConfig.randomised`, the learned stages' training ranges) or ``heldout``
    (:func:`heldout_look_config`, outside them)."""
    makers = {"default": SynthConfig, "randomised": SynthConfig.randomised, "heldout": heldout_look_config}
    if look not in makers:
        raise ConfigError(f"look must be one of {sorted(makers)}, got {look!r}")
    return makers[look]().validate()
