"""The model file: readable YAML, written atomically, safe-loaded and schema-checked.

Format version 2 holds one model of either kind (``kind: lifted``, the N4SID model lifted to
``[h, w, Fg, Fd]``, in the feedthrough or the paper's form; ``kind: dictionary``, the
dictionary-lifted model with the full description of its dictionary); version 1 files
(lifted models, written before the dictionary form existed) still load.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from evie_model.dictionary import RbfDictionary
from evie_model.dictionary_model import DictionaryModel
from evie_model.errors import ModelError, ModelFileError
from evie_model.lifted import LiftedModel
from evie_ros_common.errors import FileRefusedError
from evie_ros_common.files import read_text_file

__all__ = ["FORMAT", "FORMAT_VERSION", "KINDS", "KT_KEYS", "MAX_MODEL_BYTES", "NODE_DT_RANGE",
           "save_model", "load_model", "model_to_dict", "resolve_model_path",
           "thrust_coefficient", "check_node_dt"]

#: Keys under which a model's ``source`` (or ``source["plant"]``) records the pump's k_T
#: [N/V^2]; the identification writes ``k_thrust``.
KT_KEYS = ("thrust_coefficient", "k_thrust", "k_T")


def resolve_model_path(value: str) -> Path:
    """A model file path; ``''`` or ``'default'`` is the shipped model, evie_model's
    ``share/evie_model/models/default.yaml``."""
    if value in ("", "default"):
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("evie_model")) / "models" / "default.yaml"
    return Path(value)


def thrust_coefficient(source: Mapping, fallback: float) -> tuple[float, str]:
    """The pump's k_T [N/V^2] recorded in a model's ``source``, else ``fallback``.

    Returns the value and where it came from (``"model file"`` or ``"parameter"``). The
    identification turned voltages into thrust with some k_T; observer and controller must
    turn voltages into thrust and back with the same one.
    """
    plant = source.get("plant")
    for where in (source, plant if isinstance(plant, Mapping) else {}):
        for key in KT_KEYS:
            v = where.get(key)
            if isinstance(v, int | float) and not isinstance(v, bool) and v > 0:
                return float(v), "model file"
    return float(fallback), "parameter"

#: Largest model file [bytes]: a dictionary-lifted model of 100 states is about 400 kB.
MAX_MODEL_BYTES = 2**20
#: Sample times [s] a node runs a model at: at most 2 kHz (the observer takes about a quarter
#: of a core at 1 kHz here), at least 2 Hz (slower cannot hold the film). The file format
#: itself takes any dt > 0.
NODE_DT_RANGE = (5e-4, 0.5)
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml when PyYAML has it

FORMAT = "evie_lifted_model"
#: Version written; versions 1 (lifted models only, no ``kind``) and 2 are read.
FORMAT_VERSION = 2
#: Model kinds of a version-2 file.
KINDS = ("lifted", "dictionary")

_HEADER = """\
# EVIE lifted ground-effect model (evie_model.model_file, format version {version}).
# SI units: height m, velocity m/s, forces N, time s. Matrices are in deviation coordinates
# around operating_point: du = u - u0, dy = y - y0.
#   latent:  x[k+1] = A x[k] + B du[k],   dy[k] = C x[k] + D du[k]
#   lifted:  X = dy,  Al = C A C^-1,  Bl = C B
#            feedthrough: true   X[k+1] = Al X[k] + (Bl - Al D) du[k] + D du[k+1]
#            feedthrough: false  X[k+1] = Al X[k] + Bl du[k]           (the paper's form)
# noise: latent process (Q), output (R) and cross (S) covariances; fit: validation % NRMSE.
# uncertainty: each form's error on held-out data (evie_model.error_model): an
# estimate's sigma_j = output_scale_j sqrt(output_filter_j P_jj + output_coef_j . psi), psi its
# features (P_jj the filter's own variance).
"""
_HEADER_DICTIONARY = """\
# EVIE dictionary-lifted ground-effect model (evie_model.model_file, format version
# {version}, kind dictionary). SI units: height m, velocity m/s, forces N, time s.
# State X = [height, velocity, ground_force, drag_force, g(h, w, T)] (names: states), g the
# observables of `dictionary` (its equation, centres, widths, products and scales rebuild
# it; `check` is one evaluation to verify a rebuild). T[k] is the thrust of the step that
# ends at sample k. In deviations dX = X - x0, du = u - u0 (operating_point),
#   dX[k+1] = Al dX[k] + (Bl - Al D) du[k] + D du[k+1] + E (v[k+1] - v0)
# with the input observables v[k+1] = r(h[k]) F_ext[k+1] / force_scale (the dictionary's
# RBFs of the sample a step starts from times the push over the step).
# noise: Q process noise of dX (one-step residuals); the measured [h, w, g] have the sensor
# noise R = sigma_h^2 R_height + sigma_w^2 R_velocity. fit: validation % NRMSE.
# uncertainty: each form's error on held-out data (evie_model.error_model): an
# estimate's sigma_j = output_scale_j sqrt(output_filter_j P_jj + output_coef_j . psi), psi its
# features (P_jj the filter's own variance).
"""

_REQUIRED = ("format", "version", "dt", "inputs", "outputs", "feedthrough", "operating_point",
             "A", "B", "C", "D", "Al", "Bl")
_OPTIONAL = ("noise", "fit", "source", "uncertainty")
_REQUIRED_DICT = ("format", "version", "kind", "dt", "inputs", "outputs", "method",
                  "dictionary", "states", "operating_point", "Al", "Bl", "D", "E")
# Where each LiftedModel / DictionaryModel field lives in the file (for error messages).
_FILE_KEY = {"u0": "operating_point.u0", "y0": "operating_point.y0", "Q": "noise.Q",
             "R": "noise.R", "S": "noise.S", "Q/R/S": "noise", "x0": "operating_point.x0",
             "v0": "operating_point.v0", "R_height": "noise.R_height",
             "R_velocity": "noise.R_velocity", "R_height/R_velocity": "noise"}


def _matrix_rows(M: np.ndarray) -> list:
    M = np.asarray(M, dtype=float)
    if M.ndim == 1:
        return [float(x) for x in M]
    return [[float(x) for x in row] for row in M]


def _plain(key: str, value):
    """Convert to plain YAML-safe Python values (numpy scalars, tuples, paths, dates)."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value)
    if isinstance(value, np.ndarray):
        return _plain(key, value.tolist())
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, _dt.datetime | _dt.date):
        return value.isoformat()
    if isinstance(value, list | tuple):
        return [_plain(key, v) for v in value]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ModelFileError(key, f"keys must be strings, got {k!r}")
            out[k] = _plain(f"{key}.{k}", v)
        return out
    raise ModelFileError(key, f"{type(value).__name__} cannot be stored in YAML: {value!r}")


def _dictionary_to_dict(model: DictionaryModel) -> dict:
    noise = None
    if model.Q is not None or model.R_height is not None:
        noise = {k: None if getattr(model, k) is None else _matrix_rows(getattr(model, k))
                 for k in ("Q", "R_height", "R_velocity")}
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "kind": "dictionary",
        "dt": float(model.dt),
        "inputs": list(model.inputs),
        "outputs": list(model.outputs),
        "method": model.method,
        "dictionary": _plain("dictionary", model.dictionary.to_dict()),
        "states": list(model.state_names),
        "operating_point": {"u0": _matrix_rows(model.u0), "x0": _matrix_rows(model.x0),
                            "v0": _matrix_rows(model.v0)},
        "Al": _matrix_rows(model.Al),
        "Bl": _matrix_rows(model.Bl),
        "D": _matrix_rows(model.D),
        "E": _matrix_rows(model.E),
        "noise": noise,
        "fit": {str(k): float(v) for k, v in model.fit.items()},
        "source": _plain("source", model.source),
        **_uncertainty_entry(model),
        "lifted": None if model.lifted is None else {
            k: v for k, v in model_to_dict(model.lifted).items()
            if k not in ("format", "version", "kind", "source", "fit")},
    }


def _uncertainty_entry(model: LiftedModel | DictionaryModel) -> dict:
    """``{"uncertainty": {form: error model}}``, or nothing for a model without one (its file
    stays as it was)."""
    if not model.uncertainty:
        return {}
    return {"uncertainty": {form: _plain(f"uncertainty.{form}", em.to_dict())
                            for form, em in model.uncertainty.items()}}


def model_to_dict(model: LiftedModel | DictionaryModel) -> dict:
    """The file's content as plain Python data (what :func:`save_model` dumps)."""
    if isinstance(model, DictionaryModel):
        return _dictionary_to_dict(model)
    if not isinstance(model, LiftedModel):
        raise ModelFileError("<model>", f"expected a LiftedModel or DictionaryModel, got "
                                        f"{type(model).__name__}")
    noise = None
    if model.Q is not None:
        noise = {"Q": _matrix_rows(model.Q), "R": _matrix_rows(model.R),
                 "S": _matrix_rows(model.S)}
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "kind": "lifted",
        "dt": float(model.dt),
        "inputs": list(model.inputs),
        "outputs": list(model.outputs),
        "feedthrough": bool(model.feedthrough),
        "operating_point": {"u0": _matrix_rows(model.u0), "y0": _matrix_rows(model.y0)},
        "A": _matrix_rows(model.A),
        "B": _matrix_rows(model.B),
        "C": _matrix_rows(model.C),
        "D": _matrix_rows(model.D),
        "Al": _matrix_rows(model.Al),
        "Bl": _matrix_rows(model.Bl),
        "noise": noise,
        "fit": {str(k): float(v) for k, v in model.fit.items()},
        "source": _plain("source", model.source),
        **_uncertainty_entry(model),
    }


def save_model(model: LiftedModel | DictionaryModel, path: str | os.PathLike) -> Path:
    """Write ``model`` as YAML to ``path`` atomically (temp file in the same folder, fsync,
    ``os.replace``): a failure never leaves a half-written file or clobbers the old one.

    Floats are written with ``repr`` precision, so :func:`load_model` gives back the same
    numbers bit for bit.

    Returns
    -------
    Path : the written file.

    Raises
    ------
    ModelFileError
        Not a model, a ``source`` value YAML cannot hold, or the file cannot be written.
    """
    path = Path(path)
    header = _HEADER_DICTIONARY if isinstance(model, DictionaryModel) else _HEADER
    text = header.format(version=FORMAT_VERSION) + yaml.safe_dump(
        model_to_dict(model), sort_keys=False, default_flow_style=None, width=100
    )
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ModelFileError("<file>", f"folder {parent} does not exist", str(path))
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would hide the model from others
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):
            raise ModelFileError("<file>", f"cannot write: {exc}", str(path)) from exc
        raise
    return path


def _numeric_tree(key: str, value, file: str, where: str = "") -> None:
    """Reject anything but (nested lists of) numbers, e.g. YAML 1.1 strings like '1e-3'."""
    if isinstance(value, list):
        for k, v in enumerate(value):
            _numeric_tree(key, v, file, f"{where}[{k}]")
        return
    if isinstance(value, bool) or not isinstance(value, int | float):
        hint = ""
        if isinstance(value, str):
            hint = " (YAML reads 1e-3 as text: write 1.0e-3)"
        raise ModelFileError(
            key, f"element {where or '(value)'} is {value!r}, not a number{hint}", file
        )


def load_model(path: str | os.PathLike) -> LiftedModel | DictionaryModel:
    """Read a model file written by :func:`save_model` (``yaml.safe_load``, schema-checked).

    Checks: format name and version, required and unknown keys, names, matrix shapes against
    the number of inputs and outputs, finite numbers, dt > 0, symmetric PSD covariances, and
    that Al = C A C^-1 and Bl = C B (lifted), or that the dictionary rebuilds from its
    description, its names and check evaluation agree, and its size matches the matrices
    (dictionary).

    Returns
    -------
    LiftedModel or DictionaryModel
        By the file's ``kind`` (version 1 files are lifted).

    Raises
    ------
    ModelFileError
        With ``.key`` (e.g. ``"Al"``, ``"operating_point.u0"``, ``"dictionary"``) and
        ``.reason``; its message is one line naming the file, the key and the mismatch.
    """
    spath = str(path)
    try:
        text = read_text_file(path, MAX_MODEL_BYTES, "model file")
    except FileRefusedError as exc:
        raise ModelFileError("<file>", exc.reason, spath) from None
    try:
        # A model file has no YAML aliases: refuse them before anything is built (nested
        # aliases expand exponentially: a few hundred bytes can ask for gigabytes).
        if any(isinstance(e, yaml.AliasEvent) for e in yaml.parse(text, Loader=_LOADER)):
            raise ModelFileError("<yaml>", "YAML aliases (*name) are not allowed in a model "
                                 "file", spath)
        doc = yaml.load(text, Loader=_LOADER)  # a safe loader, libyaml's or Python's
    except yaml.YAMLError as exc:
        raise ModelFileError("<yaml>", f"not valid YAML: {exc}", spath) from None
    if not isinstance(doc, dict):
        raise ModelFileError("<top>", "must be a YAML mapping of model fields", spath)

    def fail(key: str, reason: str) -> ModelFileError:
        return ModelFileError(key, reason, spath)

    for key in ("format", "version"):
        if key not in doc:
            raise fail(key, f"missing (required keys: {', '.join(_REQUIRED)})")
    if doc["format"] != FORMAT:
        raise fail("format", f"must be {FORMAT!r}, got {doc['format']!r}")
    version = doc["version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise fail("version", f"must be an integer, got {version!r}")
    if version not in (1, FORMAT_VERSION):
        newer = " (written by a newer evie_estimator)" if version > FORMAT_VERSION else ""
        raise fail("version", f"is {version}, this reader knows 1 and {FORMAT_VERSION}{newer}")
    kind = doc.get("kind", "lifted") if version >= 2 else "lifted"
    if version >= 2 and "kind" not in doc:
        raise fail("kind", f"missing: one of {', '.join(KINDS)} (format version 2)")
    if kind not in KINDS:
        raise fail("kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "dictionary":
        return _load_dictionary(doc, spath)
    required = _REQUIRED + (("kind",) if version >= 2 else ())
    return _load_lifted(doc, spath, required)


def _fit_and_source(doc: dict, fail) -> tuple[dict, dict]:
    """The optional ``fit`` and ``source`` mappings of a model document."""
    fit = doc.get("fit") or {}
    source = doc.get("source") or {}
    if not isinstance(fit, dict):
        raise fail("fit", "must be a mapping of names to % figures")
    if not isinstance(source, dict):
        raise fail("source", "must be a mapping")
    return fit, source


def _keys_and_dt(doc: Any, required: tuple[str, ...], optional: tuple[str, ...],
                 fail: Callable[[str, str], ModelFileError]) -> float:
    """Check that ``doc`` is a mapping with every ``required`` key and no key outside
    ``required + optional``, and return its sample time ``dt`` [s] (finite, > 0)."""
    if not isinstance(doc, dict):
        raise fail("<top>", "must be a mapping of model fields")
    missing = [k for k in required if k not in doc]
    if missing:
        raise fail(missing[0], f"missing (required keys: {', '.join(required)})")
    unknown = sorted(str(k) for k in doc if k not in required + optional)
    if unknown:
        raise fail(unknown[0], f"unknown key (known: {', '.join(required + optional)})")
    dt = doc["dt"]
    if isinstance(dt, bool) or not isinstance(dt, int | float):
        raise fail("dt", f"must be a number of seconds, got {dt!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise fail("dt", f"must be a finite sample time > 0 s, got {dt!r}")
    return float(dt)


def _load_lifted(doc: dict, spath: str, required: tuple[str, ...], prefix: str = ""
                 ) -> LiftedModel:
    """The lifted model in ``doc`` (a whole file, or a dictionary file's ``lifted`` part,
    whose keys are named with ``prefix``)."""

    def fail(key: str, reason: str) -> ModelFileError:
        return ModelFileError(prefix + key, reason, spath)

    dt = _keys_and_dt(doc, required, _OPTIONAL, fail)
    if not isinstance(doc["feedthrough"], bool):
        raise fail("feedthrough", f"must be true or false, got {doc['feedthrough']!r}")

    op = doc["operating_point"]
    if not isinstance(op, dict) or set(op) != {"u0", "y0"}:
        raise fail("operating_point", f"must be a mapping with u0 and y0, got {op!r}")
    noise = doc.get("noise")
    if noise is not None and (not isinstance(noise, dict) or set(noise) != {"Q", "R", "S"}):
        raise fail("noise", "must be null or a mapping with Q, R and S")
    noise = noise or {"Q": None, "R": None, "S": None}
    arrays = {"A": doc["A"], "B": doc["B"], "C": doc["C"], "D": doc["D"], "Al": doc["Al"],
              "Bl": doc["Bl"], "u0": op["u0"], "y0": op["y0"], **noise}
    for key, value in arrays.items():
        if value is not None:
            _numeric_tree(prefix + _FILE_KEY.get(key, key), value, spath)
    fit, source = _fit_and_source(doc, fail)
    try:
        return LiftedModel(
            dt=dt, inputs=doc["inputs"], outputs=doc["outputs"],
            feedthrough=doc["feedthrough"], fit=fit, source=source,
            uncertainty=doc.get("uncertainty") or {}, **arrays,
        )
    except ModelFileError:
        raise
    except ModelError as exc:
        raise fail(_FILE_KEY.get(exc.key, exc.key), exc.reason) from None


def _load_dictionary(doc: dict, spath: str) -> DictionaryModel:
    """The ``kind: dictionary`` part of :func:`load_model`."""

    def fail(key: str, reason: str) -> ModelFileError:
        return ModelFileError(key, reason, spath)

    dt = _keys_and_dt(doc, _REQUIRED_DICT, ("noise", "fit", "source", "lifted", "uncertainty"),
                      fail)
    op = doc["operating_point"]
    if not isinstance(op, dict) or set(op) != {"u0", "x0", "v0"}:
        raise fail("operating_point", f"must be a mapping with u0, x0 and v0, got {op!r}")
    noise = doc.get("noise")
    keys = {"Q", "R_height", "R_velocity"}
    if noise is not None and (not isinstance(noise, dict) or set(noise) != keys):
        raise fail("noise", "must be null or a mapping with Q, R_height and R_velocity")
    noise = noise or dict.fromkeys(keys)
    arrays = {"Al": doc["Al"], "Bl": doc["Bl"], "D": doc["D"], "E": doc["E"],
              "u0": op["u0"], "x0": op["x0"], "v0": op["v0"], **noise}
    for key, value in arrays.items():
        if value is not None:
            _numeric_tree(_FILE_KEY.get(key, key), value, spath)
    fit, source = _fit_and_source(doc, fail)
    lifted = None
    if doc.get("lifted") is not None:
        lifted = _load_lifted(doc["lifted"], spath, tuple(k for k in _REQUIRED if k not in (
            "format", "version")), prefix="lifted.")
    try:
        dictionary = RbfDictionary.from_dict(doc["dictionary"])
        model = DictionaryModel(dt=dt, inputs=doc["inputs"], outputs=doc["outputs"],
                                dictionary=dictionary, method=doc["method"], fit=fit,
                                source=source, lifted=lifted,
                                uncertainty=doc.get("uncertainty") or {}, **arrays)
    except ModelError as exc:
        raise fail(_FILE_KEY.get(exc.key, exc.key), exc.reason) from None
    states = doc["states"]
    if not isinstance(states, list) or tuple(states) != model.state_names:
        n = len(states) if isinstance(states, list) else "?"
        raise fail("states", f"list {n} names, the outputs and the dictionary's observables "
                             f"are {model.n_states}: the state names do not match the "
                             "dictionary")
    return model


def check_node_dt(model: LiftedModel | DictionaryModel) -> None:
    """Refuse a model whose dt a node cannot run (:data:`NODE_DT_RANGE`).

    Raises
    ------
    ModelFileError
    """
    lo, hi = NODE_DT_RANGE
    if not lo <= model.dt <= hi:
        raise ModelFileError("dt", f"{model.dt:g} s: a node runs models of {lo:g} to {hi:g} s "
                             f"({1 / hi:g} to {1 / lo:g} Hz)")
