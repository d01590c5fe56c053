"""Small argument checks shared by the public constructors (internal)."""

from __future__ import annotations

import numpy as np

from .errors import DimensionError, NotFiniteError, ValidationError


def as_matrix(value, name: str, shape: tuple[int | None, int | None] | None = None,
              allow_inf: bool = False) -> np.ndarray:
    """Return ``value`` as a 2-D float array, checking its shape and finiteness.

    ``shape`` entries that are ``None`` are not checked.
    """
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be a numeric matrix; got {value!r}") from exc
    if arr.ndim == 1 and shape is not None and shape[0] == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2:
        raise DimensionError(f"{name} must be a 2-D matrix; got an array with {arr.ndim} dimension(s)"
                             f" and shape {arr.shape}")
    if shape is not None:
        for axis, (want, have) in enumerate(zip(shape, arr.shape)):
            if want is not None and want != have:
                what = "rows" if axis == 0 else "columns"
                raise DimensionError(f"{name} has the wrong number of {what}: expected {want},"
                                     f" got {have} (shape {arr.shape})")
    _check_finite(arr, name, allow_inf)
    return arr


def as_vector(value, name: str, size: int | None = None, allow_inf: bool = False) -> np.ndarray:
    """Return ``value`` as a 1-D float array of length ``size`` (if given)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be a numeric vector; got {value!r}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise DimensionError(f"{name} must be a vector; got shape {arr.shape}")
    if size is not None and arr.size != size:
        raise DimensionError(f"{name} has the wrong length: expected {size}, got {arr.size}")
    _check_finite(arr, name, allow_inf)
    return arr


def _check_finite(arr: np.ndarray, name: str, allow_inf: bool) -> None:
    bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise NotFiniteError(f"{name} must be finite{'' if not allow_inf else ' or infinite (not NaN)'};"
                             f" entry {idx} is {arr[idx]}")


def check_probability(p: float, name: str = "risk") -> float:
    """Check the risk parameter ``0.5 < p < 1`` of the chance constraints (paper eq. (3g))."""
    try:
        value = float(p)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be a number with 0.5 < {name} < 1; got {p!r}") from exc
    if not (0.5 < value < 1.0):
        raise ValidationError(f"{name} must satisfy 0.5 < {name} < 1 (probability of satisfying each"
                              f" chance constraint); got {value}")
    return value


def settings_of(cls, value, name: str):
    """A frozen settings dataclass from a user's value: ``True`` the defaults, ``False``/``None`` off (``None``), a dict
    its fields (an unknown key is an error naming the allowed ones), an instance itself."""
    if value is None or value is False:
        return None
    if value is True:
        return cls()
    return from_fields(cls, value, name, "True, False, a dict of settings or")


def from_fields(cls, value, name: str, also: str = "a dict of its fields or"):
    """An instance of the dataclass ``cls`` itself, or one built from a dict of its fields (an unknown key is an
    error naming the allowed ones); anything else is an error naming ``name`` and what it may be (``also``)."""
    if isinstance(value, cls):
        return value
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValidationError(f"{name}: unknown setting {unknown[0]!r}; allowed keys: "
                                  f"{sorted(cls.__dataclass_fields__)}")
        return cls(**value)
    raise ValidationError(f"{name} must be {also} a {cls.__name__}; got {value!r}")


def is_real(v) -> bool:
    """A real number (Python or NumPy), not a bool."""
    import numbers

    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def is_bool(v) -> bool:
    """``True``/``False`` (Python or NumPy)."""
    return isinstance(v, (bool, np.bool_))


def positive_integer(v, name: str) -> int:
    """``v`` as an ``int`` >= 1 (an integral float or NumPy integer too), else an error naming ``name``."""
    if is_real(v) and np.isfinite(v) and float(v) == int(v) and int(v) >= 1:
        return int(v)
    raise ValidationError(f"{name} must be an integer of at least 1; got {v!r}")
