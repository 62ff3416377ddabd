"""Every command the README and the guides in docs/ show, checked against the code.

Each line of a ``bash`` block is a command a user will copy. Nothing here needs a rig or a
distribution install, so a command is checked as far as that allows:

- the project's executables (``stack``, ``identify``, ``report``, ...: by name, by their
  installed path, or through ``ros2 run``) are started with the shown arguments and stopped
  the moment their own argument parser has accepted them (nothing runs);
- a node's ``--ros-args`` name only parameters of its table, with values it accepts, and a
  ``--params-file`` that the workspace installs;
- ``python SCRIPT ...`` names a script of the repository, parsed the same way;
- ``make`` names targets of the Makefile, ``source`` and ``cd`` paths that exist;
- the few outside commands (``colcon``, ``ros2 security``, ``kill``) are named in
  ``OUTSIDE``. Anything else fails: a guide cannot show a command nobody checks.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import re
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL = ROOT / "ros2_ws" / "install"
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: Commands of other projects the guides may show (the first word, or the first two).
OUTSIDE = {"colcon", "kill", "ros2 security"}
#: The nodes' parameter tables (module, attribute: a table or a function giving one).
NODE_TABLES = {
    "sim_node": ("evie_sim_node.sim_config", "parameter_table"),
    "observer_node": ("evie_estimator.observers.config", "PARAMETERS"),
    "controller_node": ("evie_controller.parameters", "PARAMETERS"),
}
#: Parameters every rclpy node declares itself.
ROS_PARAMETERS = {"use_sim_time"}
#: The block's working directory, relative to the repository, kept among its variables.
CWD = "\0cwd"


class _ParsedError(Exception):
    """Raised once an executable's parser has accepted its arguments."""


def _executables() -> dict[str, Path]:
    """Every installed executable of the workspace: name -> path (lib/PKG/EXE)."""
    out = {}
    for pkg in sorted(INSTALL.glob("*/lib/*")):
        if pkg.parent.parent.name == pkg.name:
            for exe in pkg.iterdir():
                if exe.is_file():
                    out[exe.name] = exe
    return out


EXECUTABLES = _executables()


def _blocks(path: Path) -> list[tuple[int, str]]:
    """The ``bash`` blocks of a markdown file: (first line number, text)."""
    out, lines, start = [], None, 0
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if lines is None and line.strip() == "```bash":
            lines, start = [], i + 1
        elif lines is not None and line.strip() == "```":
            out.append((start, "\n".join(lines)))
            lines = None
        elif lines is not None:
            lines.append(line)
    return out


def _commands(block: str) -> list[str]:
    """The block's command lines: continuations joined, comments and blank lines dropped,
    a usage line's optional ``[...]`` parts left out."""
    text = block.replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = re.sub(r"\[[^\]]*\]", "", line)
        if shlex.split(line, comments=True):
            out.append(line)
    return out


def _expand(line: str, env: dict[str, str]) -> str:
    """The shell expansions the guides use: ``$(ros2 pkg prefix PKG)``, ``${V%suffix}``,
    ``${V}`` and ``$V``."""
    line = re.sub(r"\$\(ros2 pkg prefix (\w+)\)", lambda m: str(INSTALL / m.group(1)), line)
    line = re.sub(r"\$\{(\w+)%([^}]*)\}",
                  lambda m: env.get(m.group(1), "").removesuffix(m.group(2)), line)
    return re.sub(r"\$\{?(\w+)\}?", lambda m: env.get(m.group(1), m.group(0)), line)


def _entry_point(path: Path):
    """The console-script function behind an installed executable."""
    head = path.read_text(errors="replace")[:400]
    found = re.search(r"EASY-INSTALL-ENTRY-SCRIPT: '([^']+)','console_scripts','([^']+)'", head)
    assert found, f"{path}: not a console script of this workspace"
    dist, name = found.groups()
    for ep in importlib.metadata.distribution(dist).entry_points:
        if ep.group == "console_scripts" and ep.name == name:
            return ep.load()
    raise AssertionError(f"{path}: no entry point {name} in {dist}")


def _parse_only(main, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """Call ``main`` with ``argv`` until its argument parser has accepted them."""
    real = argparse.ArgumentParser.parse_args

    def parsed(self, args=None, namespace=None):
        raise _ParsedError(real(self, args, namespace))

    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", parsed)
        m.setattr(sys, "argv", argv)
        try:
            main(argv[1:]) if _takes_argv(main) else main()
        except _ParsedError:
            return
        except SystemExit as exc:
            if exc.code == 0 and "--help" in argv:  # the help, printed
                return
            raise AssertionError(f"{shlex.join(argv)}: refused (exit {exc.code})") from None
    raise AssertionError(f"{shlex.join(argv)}: returned before parsing any argument")


def _takes_argv(main) -> bool:
    import inspect

    return bool(inspect.signature(main).parameters)


def _check_node(exe: str, args: list[str]) -> None:
    """A node's ``--ros-args``: its parameters, their values, its params files."""
    from evie_ros_common.param_table import coerce

    module, attr = NODE_TABLES[exe]
    table = getattr(importlib.import_module(module), attr)
    table = table() if callable(table) else table
    assert not args or args[0] == "--ros-args", f"{exe}: arguments other than --ros-args"
    it = iter(args[1:])
    for flag in it:
        value = next(it, None)
        assert value is not None, f"{exe}: {flag} without a value"
        if flag == "-p":
            name, _, raw = value.partition(":=")
            if name in ROS_PARAMETERS:
                continue
            assert name in table, f"{exe}: no parameter {name!r}"
            import yaml

            coerce(name, table[name], yaml.safe_load(raw))
        elif flag == "--params-file":
            assert (ROOT / "ros2_ws" / value).is_file() or Path(value).is_file(), \
                f"{exe}: no params file {value}"
        else:
            assert flag == "-r", f"{exe}: unexpected {flag}"


def _check_python(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    script = ROOT / argv[1]
    assert script.is_file(), f"no script {argv[1]}"
    spec = importlib.util.spec_from_file_location(f"_doc_{script.stem}", script)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.syspath_prepend(str(script.parent))
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    _parse_only(module.main, [str(script), *argv[2:]], monkeypatch)


def _check(line: str, env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    """One command line (module docstring)."""
    loop = re.fullmatch(r"\s*for (\w+) in (\S+); do (.+); done\s*", line)
    if loop:  # the body, with the loop variable one of its items
        env = {**env, loop.group(1): loop.group(2).replace("*", "x")}
        line = loop.group(3)
    for part in _expand(line, env).split("&&"):
        words = shlex.split(part, comments=True)
        if words and words[-1] == "&":
            words = words[:-1]
        if not words:
            continue
        if all(re.fullmatch(r"\w+=.*", w) for w in words):  # assignments
            env.update(w.split("=", 1) for w in words)
            continue
        head = words[0]
        if head in OUTSIDE or " ".join(words[:2]) in OUTSIDE:
            continue
        if head == "export":
            env.update(w.split("=", 1) for w in words[1:] if "=" in w)
        elif head == "make":
            targets = re.findall(r"(?m)^([\w-]+):", (ROOT / "Makefile").read_text())
            for target in words[1:]:
                assert target in targets, f"make: no target {target}"
        elif head == "source":
            cwd = ROOT / env.get(CWD, "")
            assert words[1].startswith("/opt/ros/") or (cwd / words[1]).is_file() or (
                words[1] == "install/setup.bash" and (cwd / "install").is_dir()), line
        elif head == "cd":
            assert (ROOT / env.get(CWD, "") / words[1]).is_dir(), line
            env[CWD] = str(Path(env.get(CWD, "")) / words[1])
        elif head == "python":
            _check_python(words, monkeypatch)
        else:
            if words[:2] == ["ros2", "run"]:
                words = [words[3], *words[4:]]
            exe = Path(words[0]).name
            assert exe in EXECUTABLES, f"{line}: unknown command {words[0]!r}"
            if exe in NODE_TABLES:
                _check_node(exe, words[1:])
            else:
                _parse_only(_entry_point(EXECUTABLES[exe]), [exe, *words[1:]], monkeypatch)


def _inline(path: Path) -> list[str]:
    """The commands written inline (a code span that starts with one of the workspace's
    executables and gives it arguments), outside the blocks."""
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    spans = (m.group(1) for m in re.finditer(r"`([^`\n]+)`", text))
    return [s for s in spans if len(s.split()) > 1 and s.split()[0] in EXECUTABLES]


CASES = [(path, start, block) for path in DOCS for start, block in _blocks(path)]


@pytest.mark.parametrize("path, start, block", CASES,
                         ids=[f"{p.name}:{s}" for p, s, _ in CASES])
def test_every_command_shown_parses(path, start, block, monkeypatch):
    env: dict[str, str] = {}
    commands = _commands(block)
    assert commands, f"{path.name}:{start}: an empty bash block"
    for line in commands:
        _check(line, env, monkeypatch)


@pytest.mark.parametrize("path", DOCS, ids=[p.name for p in DOCS])
def test_every_command_written_inline_parses(path, monkeypatch):
    for line in _inline(path):
        _check(line, {}, monkeypatch)


def test_the_guides_are_all_checked_and_linked():
    # every guide has commands or links the README; the README links every guide
    readme = (ROOT / "README.md").read_text()
    for path in DOCS[1:]:
        assert f"docs/{path.name}" in readme, f"the README does not link {path.name}"
    # the README's and the guides' blocks and spans (a regex gone wrong: none)
    assert len(CASES) >= 12 and sum(len(_inline(p)) for p in DOCS) >= 20
