"""TOML that the commands write: a config as TOML (``to_toml``, the writer of ``hydrojax config
show``), a TOML file written atomically (``write_toml``), and the actuator tables with an
identification's estimates in place (``identified_tables``)."""

from __future__ import annotations

import math


def _toml_value(v) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML form for {type(v).__name__} {v!r}")


def _toml_key(k: str) -> str:
    import re

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def to_toml(cfg: dict, prefix: str = "") -> str:
    """A config dict as TOML text that ``load`` reads back to the same dict: the keys of a table
    first, then its non-empty sub-tables as [section.sub] headers."""
    lines = []
    tables = {k: v for k, v in cfg.items() if isinstance(v, dict) and v}
    for k, v in cfg.items():
        if k not in tables:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in tables.items():
        name = f"{prefix}{_toml_key(k)}"
        body = to_toml(v, f"{name}.")
        lines += ["", f"[{name}]", body] if body else ["", f"[{name}]"]
    return "\n".join(lines).strip("\n")


def write_toml(path, tables: dict, header: str = "") -> str:
    """Write {section: {key: value}} atomically as TOML (``to_toml``), after the ``header`` comment lines."""
    from experiments.runtime import files

    return files.write_text(path, (header.rstrip() + "\n\n" if header else "") + to_toml(tables) + "\n")


def identified_tables(params: dict, result, payload: float) -> dict:
    """The parameter tables (``hydrojax.arm.load_params`` form) with the estimates in place."""
    import copy

    import numpy as np

    from hydrojax.arm import HYDRAULIC_KEYS
    from tuning.identify import PARAMS

    out = copy.deepcopy(params)
    out.setdefault("payload", {})["mass"] = payload
    for row in result.table:
        paths = PARAMS[row["parameter"]][0] if row["parameter"] in PARAMS else (tuple(row["parameter"].split(".")),)
        for path in paths:
            if path == ("body", "payload_mass"):
                out["payload"]["mass"] = row["estimate"]
                continue
            key = path[1]
            section = HYDRAULIC_KEYS[key][0] if path[0] == "hyd" else "nonlinearities"
            vals = out[section][key]
            f = row["factor"]
            if row["joint"] is None:
                out[section][key] = (np.asarray(vals, float) * f).tolist() if isinstance(vals, list) else float(vals) * f
            else:
                vals = list(np.broadcast_to(np.asarray(vals, float), (len(result.sigma_q),)))
                vals[row["joint"]] = float(vals[row["joint"]]) * f
                out[section][key] = [float(x) for x in vals]
    return out
