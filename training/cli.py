"""The training scripts' command lines, built from their ``Args`` dataclasses: every field an
option (``--num-envs`` for ``num_envs``) whose help is the field's comment in the source (the
trailing comment, else the comment block above it) and whose default ``--help`` shows; and a
``--scenario`` that is checked at once, so a bad name is one ``error:`` line, not a traceback."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re


def field_comments(cls) -> dict[str, str]:
    """``{field: comment}`` from the class's source (trailing comment, else the block above)."""
    out, block = {}, []
    for line in inspect.getsource(cls).splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            block.append(stripped.lstrip("#").strip())
            continue
        m = re.match(r"(\w+)\s*:[^=]+=.*?(?:#\s*(.*))?$", stripped)
        if m and not stripped.startswith(("def ", "class ")):
            above = [c for c in block if len(c.split()) > 2]  # not a section header ("# PPO")
            out[m.group(1)] = m.group(2) or " ".join(above)
        block = []
    return out


def dataclass_parser(cls, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    comments = field_comments(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        help_ = (comments.get(f.name) or f.name.replace("_", " ")).replace("%", "%%")
        if isinstance(f.default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                           help=help_)
        else:
            p.add_argument(flag, type=type(f.default), default=f.default, help=help_)
    return p


def parse(cls, description: str, argv=None):
    """``cls(**options)``; a ``scenario`` that does not load is an ``error:`` line (exit 2)."""
    p = dataclass_parser(cls, description)
    args = cls(**vars(p.parse_args(argv)))
    scenario = getattr(args, "scenario", None)
    if scenario:
        import formation_env
        from formation_env.scenario.generate import FAMILIES

        try:
            if scenario not in FAMILIES:  # a mission family draws its scenarios itself
                formation_env.load_scenario(scenario)
        except ValueError as exc:
            p.error(f"--scenario: {' '.join(str(exc).split())}")
    return args
