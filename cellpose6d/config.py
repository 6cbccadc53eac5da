"""PipelineConfig: which stage runs under which name, with which parameters. YAML in/out.

Typed (pydantic, strict): a wrong type, an out-of-range value or an unknown key raises
:class:`~cellpose6d.errors.ConfigError` naming the field path (``config.verify.min_score``).
``PipelineConfig()`` is the product default (see :meth:`PipelineConfig.product_default`);
``PipelineConfig.classical()`` is the network-free pipeline.

Example YAML (every key optional; a stage is a name or ``{name, params}``)::

    segmenter: auto
    estimator: {name: fpfh, params: {voxel_frac: 0.05}}
    refiner: {name: icp-p2l, params: {max_iterations: 30}}
    fallback_estimator: null
    verify: {enabled: true, min_score: 0.6}   # or {sensor: kinect}: that sensor's calibration
    collision: {enabled: true, penetration_tol: 0.005}
    grasps: {enabled: true, max_grasps: 5}
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import ConfigError
from .yamlio import read_yaml

# Shipped network weights + manifests (written by ``cellpose6d train ... --install``).
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "objects" / "weights"

# The product default's learned estimator, used when its weights are shipped. The default
# segmenter ("auto") picks the centre-voting network where its weights fit the library.
DEFAULT_ESTIMATOR = "pixelfusion-rgbd"
DEFAULT_SEGMENTER = "auto"


class _Strict(BaseModel):
    # strict: "0.6" is not a float and "no" not a bool; forbid: a misspelled key is an error.
    model_config = ConfigDict(extra="forbid", strict=True, validate_assignment=True)

    def __init__(self, **kw: Any) -> None:
        try:
            super().__init__(**kw)
        except ValidationError as e:
            raise ConfigError(_explain(e, type(self).__name__)) from None


class StageConfig(_Strict):
    """A registered stage name (see ``cellpose6d.registry``) and its keyword parameters.

    >>> StageConfig("icp-p2l", {"max_iterations": 30}).name
    'icp-p2l'
    """

    name: str = Field(min_length=1)
    params: dict[str, Any] = Field(default_factory=dict)

    def __init__(self, name: str | None = None, params: dict[str, Any] | None = None, **kw: Any) -> None:
        if name is not None:
            kw["name"] = name
        if params is not None:
            kw["params"] = params
        super().__init__(**kw)


class VerifyTolerances(_Strict):
    """The depth verifier's per-pixel tolerance (``verify/depth.py``), metres:
    ``tau(z) = max(tau_min_m, tau_diam_frac * diameter, noise_k * sigma_1m * z**2)``."""

    tau_min_m: float = Field(0.005, gt=0.0, le=0.1)
    tau_diam_frac: float = Field(0.02, ge=0.0, le=0.5)
    # Depth noise std at 1 m (m) of a z^2 model; per sensor: python -m cellpose6d.eval.verify_calibration.
    sigma_1m: float = Field(0.0015, ge=0.0, le=0.05)
    noise_k: float = Field(3.0, ge=0.0, le=20.0)


# Per depth-sensor model: (tolerances, min_score) calibrated on 20 generated frames of that
# model of docs/sensors.md, seed 6100, never trained on (benchmarks/verify_calibration.py,
# docs/real_sensor.md): sigma_1m covers 90 % of the GT-pose residuals, min_score accepts none of
# the 38-75 ADD-S-wrong fpfh + icp-p2l hypotheses (too few to bound a 1 % rate: see the docs).
_TOL = {"tau_min_m": 0.005, "tau_diam_frac": 0.02, "noise_k": 3.0}
VERIFY_SENSORS: dict[str, tuple[dict[str, float], float]] = {
    "basic": ({**_TOL, "sigma_1m": 0.002242}, 0.596),
    "kinect": ({**_TOL, "sigma_1m": 0.003634}, 0.689),
    "stereo": ({**_TOL, "sigma_1m": 0.001685}, 0.752),
    "tof": ({**_TOL, "sigma_1m": 0.00309}, 0.746),
}


class VerifyConfig(_Strict):
    """``sensor``: a depth-sensor model of :data:`VERIFY_SENSORS`, whose calibrated
    ``tolerances`` and ``min_score`` are taken where they are not given; None: the defaults.
    The sensor is applied when the section is built (YAML, constructor,
    ``cfg.replace(verify={"sensor": "tof"})``); assigning ``sensor`` afterwards keeps the values.
    A cell's own calibration (its frames with GT poses) gives both explicitly."""

    enabled: bool = True
    sensor: str | None = None
    # Below this verification score a part is reported but never grasp-ready. 0.75 is calibrated
    # on held-out generated scenes with randomised looks (benchmarks/grasp_filter.py --poses
    # pipeline, docs/benchmarks.md): with the pipeline's own segmentation, grasp-ready parts
    # scoring 0.60-0.75 include wrong classes and flipped poses; above 0.75 none failed.
    min_score: float = Field(0.75, ge=0.0, le=1.0)
    # ... and this for parts scored on their averaged depth (per-pixel noise above the verifier's
    # floor, ``VerifyScores.averaged``): their scores rest on weaker evidence. 0.85 let no failing
    # grasp through on held-out-look frames (benchmarks/grasp_filter.py --look heldout,
    # docs/sensors.md), where 0.75 let 1 in 16 (GT masks) and 2 in 8 (own segmentation) through.
    min_score_averaged: float = Field(0.85, ge=0.0, le=1.0)
    tolerances: VerifyTolerances = Field(default_factory=VerifyTolerances)
    params: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _from_sensor(cls, data: Any) -> Any:
        # A named sensor fills what is not stated; stated values win (dump -> load round-trips).
        if not isinstance(data, dict) or data.get("sensor") is None:
            return data
        name = data["sensor"]
        if name not in VERIFY_SENSORS:
            raise ValueError(f"sensor must be one of {sorted(VERIFY_SENSORS)} or null, got {name!r}")
        tol, min_score = VERIFY_SENSORS[name]
        return {"min_score": min_score, "tolerances": dict(tol), **data}

    @field_validator("params")
    @classmethod
    def _no_tolerances_in_params(cls, v: dict[str, Any]) -> dict[str, Any]:
        both = sorted(set(v) & set(VerifyTolerances.model_fields))
        if both:
            raise ValueError(f"{', '.join(both)}: state the tolerances in verify.tolerances, not in params")
        return v

    def ready_threshold(self, averaged: bool) -> float:
        """The verification score a part needs to be grasp-ready."""
        return max(self.min_score, self.min_score_averaged) if averaged else self.min_score

    def verifier_params(self) -> dict[str, Any]:
        """The DepthVerifier's keyword arguments: the tolerances and ``params``."""
        return {**self.tolerances.model_dump(), **self.params}


class CollisionConfig(_Strict):
    enabled: bool = True
    # A pose penetrating the static cell geometry or other parts deeper than this (m) is implausible.
    penetration_tol: float = Field(0.005, ge=0.0, le=0.1)
    params: dict[str, Any] = Field(default_factory=dict)


class GraspConfig(_Strict):
    enabled: bool = True
    max_grasps: int = Field(5, ge=1, le=1000)
    # Lazy grasp check: stop checking a part's ranked grasps once its best
    # min(max_grasps, max_free_grasps) feasible ones are certain, and report those (exactly the
    # first of the full ranked list; grasp-ready is unchanged). None = check every grasp, all
    # parts in one batch: on crowded bins (most parts with 0-3 feasible grasps) the faster
    # setting, so neither the product default nor fast sets it (docs/runtime.md).
    max_free_grasps: int | None = Field(None, ge=1, le=1000)
    # Check no grasps of a part whose verification score already rules out grasp-ready (its
    # result then lists none, with a note; its collision check is made as before).
    skip_unready: bool = False
    params: dict[str, Any] = Field(default_factory=dict)


def _weights_exist(name: str) -> bool:
    return (WEIGHTS_DIR / f"{name}.pt").is_file()


def _default_segmenter() -> StageConfig:
    return StageConfig(DEFAULT_SEGMENTER)


def _default_estimator() -> StageConfig:
    return StageConfig(DEFAULT_ESTIMATOR if _weights_exist(DEFAULT_ESTIMATOR) else "fpfh")


def _default_refiner() -> StageConfig:
    return StageConfig("icp-multiscale" if _weights_exist(DEFAULT_ESTIMATOR) else "icp-p2l")


def _default_fallback() -> StageConfig | None:
    # 3 RANSAC restarts (the classical estimator: 5): as the second opinion its hypotheses
    # are verified before refinement; 3 gave the same poses on 12 held-out frames (docs/runtime.md).
    return StageConfig("fpfh", {"restarts": 3}) if _weights_exist(DEFAULT_ESTIMATOR) else None


def _default_violation() -> float | None:
    return 0.3 if _weights_exist(DEFAULT_ESTIMATOR) else None


class PipelineConfig(_Strict):
    """All stage choices. The defaults are the product default (:meth:`product_default`)."""

    segmenter: StageConfig = Field(default_factory=_default_segmenter)
    estimator: StageConfig = Field(default_factory=_default_estimator)
    refiner: StageConfig = Field(default_factory=_default_refiner)
    # Estimator used for an instance the main estimator cannot handle (None = report low score).
    fallback_estimator: StageConfig | None = Field(default_factory=_default_fallback)
    # Also re-estimate with the fallback (then refine and verify; the better verified pose is
    # kept) an instance whose refined pose makes the camera see through the model on more than
    # this fraction of its pixels (VerifyScores.free_space_violation). None = only on failure.
    # A true pose stays under 0.02 on 90 % of generated instances; every wrong pose of the
    # learned estimator + multiscale ICP measured was above 0.23 (docs/benchmarks.md).
    fallback_max_violation: float | None = Field(default_factory=_default_violation, ge=0.0, lt=1.0)
    # Challenge every part's chosen pose with its plausible half-turn flips (not the declared
    # symmetries; estimate/hypotheses.py), refined and verified, the best verified one wins:
    # a one-pose estimator leaves parts turned round that depth alone would reject.
    flip_challenge: bool = False
    # Whether the second opinion goes on to the fallback estimator for the parts whose
    # half-turn flips do not settle them; False: flips only (those parts stay low-scored,
    # never grasp-ready; the fallback still handles instances the main estimator fails on).
    second_opinion_fallback: bool = True
    # The second opinion also offers each such part's other look-alike turns (rotations mapping
    # its principal axes onto each other: quarter turns, half-turns about diagonals;
    # estimate/hypotheses.lookalike_turns): this many per part, those that verify best before
    # refinement, are refined beside its half-turn flips. 0: the flips only.
    second_opinion_turns: int = Field(2, ge=0, le=24)
    # Also give the second opinion to a part whose chosen pose verifies below this score (it
    # may explain too little of its mask without seeing through the model); None: only by
    # fallback_max_violation. Figures: docs/benchmarks.md, "Second opinion".
    second_opinion_below_score: float | None = Field(0.6, ge=0.0, le=1.0)
    # The second opinion also asks the main estimator again, on the part's mask seen other ways
    # (estimate/hypotheses.mask_variants: eroded, dilated, halves): this many of those poses per
    # part, those that verify best before refinement, are refined beside the flips. 0: none.
    # Figures: docs/benchmarks.md, "Second opinion".
    second_opinion_variants: int = Field(2, ge=0, le=8)
    verify: VerifyConfig = Field(default_factory=VerifyConfig)
    collision: CollisionConfig = Field(default_factory=CollisionConfig)
    grasps: GraspConfig = Field(default_factory=GraspConfig)
    # When the segmenter does not know the class, the estimator returns one hypothesis per
    # library object; with max_candidates > 0 only the best few (by estimator score) are refined
    # and verified. 0 = all.
    max_candidates: int = Field(0, ge=0)
    # Where the segmenter leaves an instance's class open (several ranked classes with their
    # probabilities), estimate its further classes only where they could still be chosen over
    # its best class's verified pose (Pipeline._classes_that_can_win: the same choice, less
    # work); False: every class of every instance. Used where the verifier's choice is its
    # depth score plus class prior alone (no colour-edge term) and max_candidates is 0.
    prune_classes: bool = True
    num_threads: int = Field(2, ge=1, le=256)
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:\d+)?)$")

    @field_validator("segmenter", "estimator", "refiner", "fallback_estimator", mode="before")
    @classmethod
    def _stage_from_name(cls, v: Any) -> Any:
        # YAML and replace() may name a stage by its registry name alone.
        return {"name": v} if isinstance(v, str) else v

    @classmethod
    def product_default(cls) -> "PipelineConfig":
        """The default a cell gets (also ``PipelineConfig()``): the ``auto`` segmenter (the
        centre-voting network where its weights fit the library, else the classical one) and
        the pixel-wise fusion network (``pixelfusion-rgbd``) when its weights are in
        ``objects/weights/``, refined by coarse-to-fine Open3D ICP, with
        FPFH + RANSAC as the second opinion for parts whose refined pose sees through the model
        on > 30 % of its pixels. Without the estimator's weights: :meth:`classical`.
        Figures in docs/benchmarks.md (whole-pipeline table)."""
        return cls()

    @classmethod
    def fast(cls) -> "PipelineConfig":
        """The learned path made cheaper per frame: the product default's segmenter (``auto``)
        and pixel-wise fusion network, both on onnxruntime (``backend: onnx``; the segmenter's
        mirrored pass only where its first pass's mean class confidence is below 0.95:
        ``tta_below``), refined by
        single-scale point-to-plane ICP (8 iterations in 2 visibility rounds, <= 250 observed
        points on a 4 mm voxel grid; the depth of parts with >= 2.5 mm of per-pixel noise
        averaged over 3 x 3 pixels first, as the product default's ICP does), verification and the collision scene's part silhouettes
        ray-cast on every second pixel row and column (a quarter of the rays), and a second
        opinion of half-turn flips only (no look-alike turns, no FPFH + RANSAC) for parts whose
        pose sees through the model on > 30 % of its pixels. The grasp filter is the product
        default's, but checks no grasps of a part whose verification score rules out
        grasp-ready (``grasps.skip_unready``). Needs the estimator's weights (else ConfigError
        here) and onnxruntime (else ConfigError when the Pipeline is built). Latency and
        accuracy against the product default: docs/runtime.md."""
        if not _weights_exist(DEFAULT_ESTIMATOR):
            raise ConfigError(f"the fast configuration needs the {DEFAULT_ESTIMATOR} weights in {WEIGHTS_DIR}; "
                              "expected them there (or use PipelineConfig.classical())")
        return cls(segmenter=StageConfig(DEFAULT_SEGMENTER, {"backend": "onnx", "network": {"tta_below": 0.95}}),
                   estimator=StageConfig(DEFAULT_ESTIMATOR, {"backend": "onnx"}),
                   refiner=StageConfig("icp-p2l", {"max_iterations": 8, "max_points": 250, "voxel_m": 0.004,
                                                   "smooth_px": 1, "smooth_min_noise_m": 0.0025}),
                   fallback_max_violation=0.3, second_opinion_fallback=False, second_opinion_turns=0,
                   second_opinion_below_score=None, second_opinion_variants=0,
                   verify=VerifyConfig(params={"ray_stride": 2}),
                   collision=CollisionConfig(params={"render_stride": 2}),
                   grasps=GraspConfig(skip_unready=True))

    @classmethod
    def named(cls, name: str) -> "PipelineConfig":
        """The configuration called ``name``: "product" (:meth:`product_default`), "fast"
        (:meth:`fast`) or "classical" (:meth:`classical`)."""
        makers = {"product": cls.product_default, "fast": cls.fast, "classical": cls.classical}
        if name not in makers:
            raise ConfigError(f"unknown configuration {name!r}; expected one of {sorted(makers)}")
        return makers[name]()

    @classmethod
    def classical(cls) -> "PipelineConfig":
        """The network-free pipeline: classical segmenter, FPFH + RANSAC, point-to-plane ICP."""
        return cls(segmenter=StageConfig("classical"), estimator=StageConfig("fpfh"),
                   refiner=StageConfig("icp-p2l"), fallback_estimator=None, fallback_max_violation=None)

    @classmethod
    def from_dict(cls, d: Any, where: str = "config") -> "PipelineConfig":
        """Validate a mapping (e.g. parsed YAML); keys not given take the product default."""
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(d).__name__}")
        return _validate(cls, d, where)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "PipelineConfig":
        return cls.from_dict(read_yaml(path, "config file"), where=str(path))

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump()

    def to_yaml(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    def replace(self, **fields: Any) -> "PipelineConfig":
        """Validated copy with some fields swapped; stages by name, e.g.
        ``cfg.replace(refiner="kiss")``."""
        return _validate(type(self), {**self.model_dump(), **fields}, "config")


def _validate(model: type[BaseModel], data: dict[str, Any], where: str) -> Any:
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_explain(e, where)) from None


def _explain(e: ValidationError, where: str) -> str:
    lines = []
    for err in e.errors():
        path = ".".join([where, *(str(p) for p in err["loc"])])
        if err["type"] == "extra_forbidden":
            lines.append(f"{path}: unknown key")
        else:
            lines.append(f"{path}: {err['msg']} (got {err.get('input')!r})")
    return "; ".join(lines)


# Nested validation must not go through the converting __init__ above (it would wrap inner
# errors and lose the outer field path): only direct construction converts errors.
for _m in (StageConfig, VerifyTolerances, VerifyConfig, CollisionConfig, GraspConfig, PipelineConfig):
    _m.__pydantic_custom_init__ = False
    _m.model_rebuild(force=True)
