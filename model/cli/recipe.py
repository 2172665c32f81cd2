"""Recipes: TOML files that say how ``reachcast build`` makes a bundle, in the words of the commands it runs.

Each table holds the options of the command that runs its stages, spelt as on its command line without the
dashes; the top level names the data's fold::

    scene = "all"            # the fold every stage that reads data trains on
    [train]                  # reachcast train: the codec, then the policy on it (always built)
    codec-epochs = 20
    [reach]                  # reachcast brs: the reachable sets (no table: none)
    v-max = [1.0, 2.0, 3.0]
    [set-generator]          # reachcast train --stage set-generator, once per seed: an ensemble's members
    seeds = [0, 1]
    set-epochs = 12
    [inference]              # reachcast set-inference, last: how the bundle serves (no table: the defaults)
    steps = 5

A value is checked by the option it stands for (its type, range and choices), and becomes that option on the
stage's command line, which the command's own parser reads: the recipe and the commands cannot drift apart.
The recipe is read with ``tomllib`` and never evaluated. The paths (--out, --data-dir, --checkpoint...) and
--stage, --seed of a member, --quiet come from ``reachcast build``, never from a recipe.
"""

from __future__ import annotations

import argparse
import difflib
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# table -> the command whose options it holds
COMMANDS = {"train": "train", "reach": "brs", "set-generator": "train", "inference": "set-inference"}
# The options each table's stages get from reachcast build (dests).
FROM_BUILD = {"train": {"stage", "out", "data_dir", "scene", "quiet"}, "reach": {"checkpoint", "quiet"},
              "set-generator": {"stage", "out", "data_dir", "scene", "quiet", "codec_from", "seed"},
              "inference": {"checkpoint", "out"}}
KIND_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


class RecipeError(ValueError):
    """A recipe that cannot be read or that asks for an option its command does not have or take."""


@dataclass(frozen=True)
class Recipe:
    """A recipe, read and checked: each table as options of its command's line (None: no such table)."""

    path: Path
    scene: str
    train: tuple[str, ...]
    reach: tuple[str, ...] | None
    set_generator: tuple[str, ...] | None
    seeds: tuple[int, ...]  # one ensemble member each, in order
    inference: tuple[str, ...] | None


def load_recipe(path: str | Path, parser: argparse.ArgumentParser) -> Recipe:
    """Read and check the recipe at ``path`` against ``parser`` (the ``reachcast`` parser); RecipeError if bad."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecipeError(f"recipe {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise RecipeError(f"recipe {path} is not valid TOML: {err}") from None
    unknown = sorted(set(data) - {"scene", *COMMANDS})
    if unknown:
        raise RecipeError(f"recipe {path}: unknown key {unknown[0]!r}{_hint(unknown[0], ['scene', *COMMANDS])}; "
                          f"a recipe holds scene and the tables {', '.join(f'[{t}]' for t in COMMANDS)}")
    scene = data.get("scene", "all")
    if not isinstance(scene, str):
        raise RecipeError(f"recipe {path}: scene = {scene!r}: expected a string, got {_type_name(scene)}")
    tables = {}
    for name in COMMANDS:
        table = data.get(name)
        if table is not None and not isinstance(table, dict):
            raise RecipeError(f"recipe {path}: {name} must be a table ([{name}]), got {_type_name(table)}")
        tables[name] = table
    members = dict(tables["set-generator"] or {})
    seeds = _seeds(path, members.pop("seeds", None)) if tables["set-generator"] is not None else ()
    commands = _subparsers(parser)
    argv = {name: None if table is None else tuple(_table_argv(path, name, members if name == "set-generator"
                                                               else table, commands[COMMANDS[name]]))
            for name, table in tables.items()}
    return Recipe(path, scene, argv["train"] or (), argv["reach"], argv["set-generator"], seeds, argv["inference"])


def _seeds(path: Path, seeds: Any) -> tuple[int, ...]:
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                           for s in seeds):
        raise RecipeError(f"recipe {path}: [set-generator] seeds = {seeds!r}: expected a list of integers >= 0, one "
                          "per ensemble member")
    if len(set(seeds)) != len(seeds):
        raise RecipeError(f"recipe {path}: [set-generator] seeds = {seeds!r}: the members' seeds must differ")
    return tuple(seeds)


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _table_argv(path: Path, table: str, values: dict[str, Any], command: argparse.ArgumentParser) -> list[str]:
    """The command-line options of ``values``, checked by ``command``'s own options."""
    flags = {flag: action for action in command._actions for flag in action.option_strings}
    argv = []
    for key, value in values.items():
        where = f"recipe {path}: [{table}] {key}"
        action = flags.get("--" + key)
        if action is None or key.startswith("-") or action.dest == "help":
            names = [f[2:] for f in flags if f.startswith("--")]
            raise RecipeError(f"{where}: unknown key; reachcast {COMMANDS[table]} has no option --{key}"
                              f"{_hint(key, names)}")
        _check_table(where, table, action)
        argv += _option_argv(where, "--" + key, value, action)
    return argv


def _check_table(where: str, table: str, action: argparse.Action) -> None:
    """RecipeError unless ``action``'s option belongs in ``table``."""
    from model.cli.set_generator_stage import OWN, READS

    dest = action.dest
    if dest in FROM_BUILD[table]:
        raise RecipeError(f"{where}: given by reachcast build (its --out, --data-dir, --quiet; the recipe's scene "
                          "and seeds), not by a recipe")
    if dest.startswith("inference_") and table != "inference":
        raise RecipeError(f"{where}: an inference setting; it belongs in [inference]")
    own = dest in OWN or dest == "set_residuals"
    if table == "train" and own:
        raise RecipeError(f"{where}: a set-generator option; it belongs in [set-generator]")
    if table == "set-generator" and not own and dest not in READS:
        raise RecipeError(f"{where}: not read by the set generator's stage (an option of the codec or the policy: "
                          "[train])")


def _option_argv(where: str, flag: str, value: Any, action: argparse.Action) -> list[str]:
    """``[flag, text...]`` for ``value``, after the checks the option itself makes."""
    kind = value_kind(action)
    if isinstance(action, argparse._StoreTrueAction):
        _text(where, value, bool)
        return [flag] if value else []
    many = action.nargs in ("+", "*")
    if many != isinstance(value, list) or (many and action.nargs == "+" and not value):
        expected = f"a list of {KIND_NAMES[kind].removeprefix('an ').removeprefix('a ')}s" if many else \
            KIND_NAMES[kind]
        raise RecipeError(f"{where} = {value!r}: expected {expected}, got {_type_name(value)}")
    texts = [_text(where, v, kind) for v in (value if many else [value])]
    for text, v in zip(texts, value if many else [value]):
        try:
            parsed = action.type(text) if callable(action.type) else text
        except (argparse.ArgumentTypeError, ValueError, TypeError) as err:
            raise RecipeError(f"{where} = {v!r}: {err}") from None
        if action.choices is not None and parsed not in action.choices:
            raise RecipeError(f"{where} = {v!r}: must be one of {list(action.choices)}")
    return [flag, *texts]


def value_kind(action: argparse.Action) -> type:
    """The Python type an option's value has: bool, int, float or str (by its argparse type's return type)."""
    if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
        return bool
    parse = action.type
    if parse is None or parse is str:
        return str
    kind = parse if isinstance(parse, type) else typing.get_type_hints(parse).get("return", str)
    return kind if kind in KIND_NAMES else str


def _text(where: str, value: Any, kind: type) -> str:
    """``value`` as command-line text, once it is of ``kind`` (an integer is a number too)."""
    ok = isinstance(value, bool) if kind is bool else not isinstance(value, bool) and (
        isinstance(value, int | float) if kind is float else isinstance(value, kind))
    if not ok:
        raise RecipeError(f"{where} = {value!r}: expected {KIND_NAMES[kind]}, got {_type_name(value)}")
    return ("true" if value else "false") if kind is bool else str(value)


def _type_name(value: Any) -> str:
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "a list",
             dict: "a table"}
    return names.get(type(value), type(value).__name__)


def _hint(key: str, names: list[str]) -> str:
    close = difflib.get_close_matches(key.replace("_", "-"), names, n=1)
    return f" (did you mean {close[0]}?)" if close else ""
