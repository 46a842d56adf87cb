"""What every options object shares: a copy with some fields replaced, an unknown field refused by name."""

from __future__ import annotations

from dataclasses import fields, replace

from .errors import InputError

__all__ = ["with_fields"]


def with_fields(cls, options, fields_: dict, *, owner: str | None = None):
    """An options object with some fields replaced.

    Parameters
    ----------
    cls : type
        A frozen options dataclass (`SettleOptions`, `DeckOptions`, `SegmentOptions`, ...).
    options : cls or None
        The options to start from (None: the defaults).
    fields_ : dict
        Field name -> value; a name the class lacks is an `InputError` naming the fields it has.
    owner : str, optional
        The function the keywords were given to, for the message (default: the class's name).

    Returns
    -------
    cls
        Checked when made.
    """
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(fields_) - names)
    if unknown:
        what = f"{cls.__name__} has no" if owner is None else f"{owner} has no option"
        raise InputError(f"{what} {', '.join(unknown)}; its fields: {', '.join(sorted(names))}")
    base = cls() if options is None else options
    if not isinstance(base, cls):
        raise InputError(f"options must be a {cls.__name__}, got {type(base).__name__}")
    return replace(base, **fields_) if fields_ else base
