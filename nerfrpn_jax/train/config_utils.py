"""Loading ml_collections config files and applying ``--config.KEY=VALUE`` overrides.

A config file is a Python file with ``get_config(arg=None) -> ml_collections.ConfigDict``
(flax examples / big_vision style). ``load_config("configs/fcos_vgg19.py:hypersim")`` loads the
file and calls ``get_config("hypersim")``; without ``:arg`` it calls ``get_config()``. A config
file may import the modules beside it by name (``import paper_defaults``): its folder is
first on ``sys.path`` while it loads, and those modules are forgotten afterwards.

Overrides use the ml_collections command-line form, ``--config.optim.lr=1e-4`` or
``--config.optim.lr 1e-4``. The value is parsed against the type of the field it replaces
(ml_collections' own ``config_path`` helpers resolve the dotted path and the type):

* bool: ``true/false/yes/no/1/0`` (case-insensitive);
* int, float: Python literals (``1e-4``, ``200``; an int is accepted for a float field);
* str: the text as given;
* tuple / list: a Python literal such as ``(0.25,0.5)`` or ``[300,1000]``, or comma
  separated values ``0.25,0.5``;
* None-valued or placeholder fields: a Python literal if it parses, otherwise the string.

Unknown keys raise `ConfigError` naming the closest existing keys.
"""

from __future__ import annotations

import ast
import difflib
import importlib.util
import json
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import ml_collections
from ml_collections.config_flags import config_path

from nerfrpn_jax import files
from nerfrpn_jax.errors import ConfigError  # noqa: F401  (raised here; importers take it from here too)

OVERRIDE_PREFIX = "--config."




def load_config(spec: str) -> ml_collections.ConfigDict:
    """Loads ``path.py`` or ``path.py:arg`` and returns its ``get_config([arg])``.

    Raises:
      ConfigError: the file does not exist, imports a module that is not there, has no
        ``get_config``, or it does not return a ConfigDict.
    """
    path, arg = _split_spec(spec)
    if not path.is_file():
        raise ConfigError(f"config file {path} not found (from --config {spec!r})")
    folder = str(path.resolve().parent)
    module_name = f"nerfrpn_config_{abs(hash(str(path.resolve())))}"
    module_spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[module_name] = module
    sys.path.insert(0, folder)
    try:
        try:
            module_spec.loader.exec_module(module)
        except ModuleNotFoundError as e:
            raise ConfigError(f"config file {path}: {e} (a config's sibling modules, such as "
                              "paper_defaults.py, must sit in its folder)") from None
        except SyntaxError as e:
            raise ConfigError(f"config file {path}: syntax error at line {e.lineno}: {e.msg}") from None
        get_config = getattr(module, "get_config", None)
        if get_config is None:
            raise ConfigError(f"config file {path} defines no get_config()")
        config = _call_get_config(get_config, arg, path)
    finally:
        sys.modules.pop(module_name, None)
        sys.path.remove(folder)
        _forget_modules_in(folder)
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"{path}: get_config() returned {type(config).__name__}, expected a ConfigDict")
    return config


def _call_get_config(get_config, arg: str | None, path: Path):
    """``get_config(arg)`` with a bad or unexpected preset turned into a ConfigError."""
    import inspect

    takes_arg = bool(inspect.signature(get_config).parameters)
    if arg is not None and not takes_arg:
        raise ConfigError(f"config file {path} takes no preset, found ':{arg}' (drop it)")
    try:
        return get_config(arg) if arg is not None else get_config()
    except ConfigError:
        raise
    except (ValueError, KeyError) as e:
        message = e.args[0] if e.args else str(e)
        raise ConfigError(f"config file {path}: get_config({arg!r}): {message}") from None


def _forget_modules_in(folder: str) -> None:
    """Drops the modules loaded from ``folder`` (a config file's siblings) from sys.modules, so
    that a config file elsewhere with a sibling of the same name gets its own."""
    for name, module in list(sys.modules.items()):
        file = getattr(module, "__file__", None)
        if file and str(Path(file).resolve().parent) == folder:
            del sys.modules[name]


def _split_spec(spec: str) -> tuple[Path, str | None]:
    # "a/b.py:arg" -> (a/b.py, arg); a Windows drive letter or a plain path has no ":arg".
    head, sep, tail = str(spec).rpartition(":")
    if sep and head.endswith(".py") and "/" not in tail:
        return Path(head), tail
    return Path(spec), None


def split_overrides(argv: Sequence[str]) -> tuple[list[str], list[tuple[str, str]]]:
    """Separates ``--config.KEY=VALUE`` / ``--config.KEY VALUE`` items from other arguments.

    Returns:
      (the other arguments in order, [(dotted key, raw value), ...] in order).

    Raises:
      ConfigError: ``--config.KEY`` is last with no value.
    """
    rest, overrides = [], []
    argv = list(argv)
    i = 0
    while i < len(argv):
        item = argv[i]
        if item.startswith(OVERRIDE_PREFIX):
            key, eq, value = item[len(OVERRIDE_PREFIX):].partition("=")
            if not eq:
                if i + 1 >= len(argv):
                    raise ConfigError(f"{item}: missing value (use {item}=VALUE)")
                value = argv[i + 1]
                i += 1
            if not key:
                raise ConfigError(f"{item}: empty config key")
            overrides.append((key, value))
        else:
            rest.append(item)
        i += 1
    return rest, overrides


def parse_override_value(raw: str, field_type: type | None, key: str = "?"):
    """Parses the text of an override for a field of ``field_type`` (module docstring)."""
    where = f"--config.{key}={raw}"
    if field_type is bool:
        lowered = raw.strip().lower()
        if lowered in ("true", "yes", "1"):
            return True
        if lowered in ("false", "no", "0"):
            return False
        raise ConfigError(f"{where}: expected a boolean (true/false), found {raw!r}")
    if field_type is str:
        return raw
    if field_type in (int, float):
        try:
            value = ast.literal_eval(raw.strip())
        except (ValueError, SyntaxError):
            value = None
        if field_type is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if field_type is float and isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{where}: expected {field_type.__name__}, found {raw!r}")
    if field_type in (tuple, list):
        text = raw.strip()
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            try:
                value = tuple(ast.literal_eval(p.strip()) for p in text.split(",") if p.strip())
            except (ValueError, SyntaxError):
                value = tuple(p.strip() for p in text.split(",") if p.strip())
        if not isinstance(value, tuple | list):
            value = (value,)
        return field_type(value)
    try:
        return ast.literal_eval(raw.strip())
    except (ValueError, SyntaxError):
        return raw


def flat_keys(config: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
    """All dotted leaf keys of a (nested) ConfigDict."""
    keys = []
    for name in config.keys():
        value = config[name]
        key = f"{prefix}{name}"
        if isinstance(value, ml_collections.ConfigDict):
            keys += flat_keys(value, key + ".")
        else:
            keys.append(key)
    return keys


def apply_overrides(
    config: ml_collections.ConfigDict, overrides: Iterable[tuple[str, str]]
) -> ml_collections.ConfigDict:
    """Sets every ``(dotted key, raw value)`` on ``config`` in place and returns it.

    Raises:
      ConfigError: an unknown key (with suggestions) or a value that does not parse as, or
        cannot be cast to, the field's type.
    """
    for key, raw in overrides:
        try:
            field_type = config_path.get_type(key, config)
        except (KeyError, AttributeError, IndexError, ValueError):
            close = difflib.get_close_matches(key, flat_keys(config), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ConfigError(f"--config.{key}: no such config key{hint}") from None
        if field_type is ml_collections.ConfigDict:
            raise ConfigError(f"--config.{key}: is a group of settings, override its fields instead")
        value = parse_override_value(raw, field_type, key)
        try:
            config_path.set_value(key, config, value)
        except (TypeError, KeyError) as e:
            raise ConfigError(f"--config.{key}={raw}: {e}") from None
    return config


def config_to_json(config: ml_collections.ConfigDict) -> str:
    """The config as indented, sorted JSON (tuples become lists)."""
    return json.dumps(json.loads(config.to_json()), indent=1, sort_keys=True)


def write_config(config: ml_collections.ConfigDict, path) -> Path:
    """Writes `config_to_json` to ``path`` atomically (`nerfrpn_jax.files`)."""
    return files.write_text(path, config_to_json(config) + "\n")


def config_differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Human-readable ``key: old -> new`` lines between two JSON-like config dicts."""
    lines = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            lines += config_differences(a, b, name + ".")
        elif a != b:
            lines.append(f"{name}: {a!r} -> {b!r}")
    return lines
