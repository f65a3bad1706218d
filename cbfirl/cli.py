"""Configs as command lines: flags generated from config dataclasses, their checks, errors.

Every config of the toolkit is a frozen dataclass whose fields carry a docstring. A
command line adds them with :func:`add_config_arguments` (one flag per field, the
docstring as its help, nested configs under a dotted prefix: ``--airl.bc-coef``) and
builds the config with :func:`config_from_args`, so a new field needs no CLI code. A
config checks its own values in ``__post_init__`` with :func:`solvers.config.require`, and
a ``Literal`` field's flag takes its values alone; a bad value, a
bad flag or a bad file is reported as one line ``error: ...`` with exit status 2, never
a traceback.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import importlib
import importlib.util
import inspect
import math
import os
import sys
import tempfile
import textwrap
import types
import typing
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from tqdm import tqdm

from cbfirl.io import CheckpointError, default_cache_dir, mark_cache
from solvers.config import ConfigError, UsageError, check_seed, first_line, literal_values


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, ``error: ...``, with exit status 2.

    Every command builds one first, so building it imports the plugins
    (:func:`load_plugins`): their settings are then valid names in its flags and help.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        try:
            load_plugins()
        except UsageError as e:
            self.exit(2, f"error: {e}\n")

    def error(self, message: str) -> typing.NoReturn:
        """Report a bad command line in one line and exit 2."""
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


PLUGINS_VARIABLE = "CBFIRL_PLUGINS"
"""The environment variable naming the plugins every command and worker imports first."""


def load_plugins(spec: str | None = None) -> list[str]:
    """Import the plugins named in ``$CBFIRL_PLUGINS`` (or ``spec``), once each.

    A plugin is a module that registers robots and env settings
    (:func:`cbfirl.systems.register_robot`, :func:`cbfirl.envs.register_setting`): a file
    path ending in ``.py`` or an importable module name, several separated by
    ``os.pathsep`` (``:``). Every command imports them before it reads its flags, and so
    does every study worker, so that a plugin's settings are valid ``--env`` names
    everywhere. Returns the module names; a plugin that fails to import or to register
    is a :class:`UsageError` of one line naming it.
    """
    spec = os.environ.get(PLUGINS_VARIABLE, "") if spec is None else spec
    names = []
    for item in (part.strip() for part in spec.split(os.pathsep)):
        if not item:
            continue
        try:
            names.append(_import_plugin(item))
        except UsageError:
            raise
        except SystemExit as e:  # a plugin may not end the command, with any status
            raise UsageError(f"plugin {item}: called sys.exit({e.code!r}) while imported") from e
        except KeyboardInterrupt as e:
            raise UsageError(f"plugin {item}: interrupted while imported") from e
        except Exception as e:  # a plugin's own error, reported as the one line it is
            raise UsageError(f"plugin {item}: {first_line(e)}") from e
    return names


def _import_plugin(item: str) -> str:
    if not item.endswith(".py"):
        if item not in sys.modules:
            importlib.import_module(item)
        return item
    path = Path(item).resolve()
    if not path.is_file():
        raise UsageError(f"plugin {item}: no such file")
    # the module name is the file's, stable across runs, so its source keys the cache
    name = "cbfirl_plugin_" + "".join(c if c.isalnum() else "_" for c in path.stem)
    loaded = sys.modules.get(name)
    if loaded is not None and Path(getattr(loaded, "__file__", "")).resolve() == path:
        return name
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module
    try:
        module_spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return name


def guarded(main: Callable[[], int]) -> int:
    """Run a command's body; bad input exits 2 with one line, never a traceback.

    Bad input: a :class:`UsageError`, a config value a config refused, a bad checkpoint.
    """
    try:
        return main()
    except ConfigError as e:  # a config built in the command's body, not from its flags
        print(f"error: {_flag('', e.field)} {e.message}", file=sys.stderr)
        return 2
    except (UsageError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


LINE_INTERVAL = 10.0
"""Seconds between progress lines where stderr is no terminal: a log a person reads."""


LINE_FORMATS = {
    False: "{desc}: {percentage:3.0f}% {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]",
    True: "{desc}: {percentage:3.0f}%{postfix} [{elapsed}<{remaining}]",
}
"""A progress line in a log, without and with a format of the caller's (whose count may be
in units of its own, as a study's weighted runs)."""


class _Lines:
    """A text stream that passes whole lines on and drops tqdm's bare line-ends."""

    def __init__(self, stream: typing.TextIO) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        if text.strip():
            self.stream.write(text)
            self.stream.flush()

    def flush(self) -> None:
        self.stream.flush()


class _LineBar(tqdm):
    """tqdm writing whole lines (at most one per ``mininterval``) for a log or a pipe."""

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        """Write the bar's state as one line, unless it is the line written last."""
        msg = (self.__str__() if msg is None else msg).strip()
        if msg and msg != getattr(self, "_last_line", None):
            self.fp.write(msg + "\n")
            self._last_line = msg
        return True


def progress_bar(iterable=None, *, enabled: bool = True, **kwargs) -> tqdm:
    """A progress report on stderr: tqdm's bar on a terminal, elsewhere a line every 10 s.

    ``enabled`` False gives a silent bar (``--quiet``, or a study's worker); ``kwargs``
    are tqdm's.
    """
    if not enabled:
        return tqdm(iterable, disable=True, **kwargs)
    if sys.stderr.isatty():
        return tqdm(iterable, file=sys.stderr, **kwargs)
    kwargs["leave"] = True  # a log keeps its last line
    # no bar drawn in a log; a caller's own format keeps its postfix, its count is not ours
    custom = "bar_format" in kwargs
    kwargs["bar_format"] = LINE_FORMATS[custom]
    return _LineBar(iterable, file=_Lines(sys.stderr), mininterval=LINE_INTERVAL, **kwargs)


def seed_arg(text: str) -> int:
    """A ``--seed`` flag's value (argparse type)."""
    return check_seed(int(text))


seed_arg.__name__ = "seed (an integer in [0, 2^32 - 1])"


def count_arg(text: str) -> int:
    """A positive integer flag's value (argparse type)."""
    value = int(text)
    if value < 1:
        raise ValueError(text)
    return value


count_arg.__name__ = "positive integer"


CACHE_PARTS = ("data", "ablation", "casadi")
"""The cache's folders: a file of one of these names would fail a study after its work."""


def writable_cache() -> Path:
    """The cache folder, checked writable (:func:`writable_folder`) before any work.

    Its folders are checked to be folders, and its root tagged as the toolkit's
    (:func:`cbfirl.io.mark_cache`), the tag prune requires before it removes anything.
    """
    root = writable_folder(default_cache_dir(), "the cache folder ($CBFIRL_CACHE)")
    check_cache_folders(root)
    mark_cache(root)
    return root


def check_cache_folders(root: Path) -> None:
    """A UsageError where the cache folder ``root`` or one of its folders is a file.

    A missing one is an empty cache.
    """
    if root.exists() and not root.is_dir():
        raise UsageError(f"the cache folder ($CBFIRL_CACHE) {root} is a file, not a folder")
    for part in (root / name for name in CACHE_PARTS):
        if part.exists() and not part.is_dir():
            raise UsageError(f"the cache's {part} is a file, not a folder: move it away")


def writable_folder(path: Path, what: str) -> Path:
    """``path`` as a folder, created if missing and probed by writing a file into it.

    Called before a command's work, so that an output it cannot write fails at once
    (a UsageError naming ``what``) rather than after the work.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except (FileExistsError, NotADirectoryError):
        raise UsageError(f"{what} {path} is a file, or inside one, not a folder") from None
    except OSError as e:
        raise UsageError(f"{what} {path} is not writable ({e.strerror})") from None
    return path


def check_choice(value: str, valid: Sequence[str], what: str) -> str:
    """``value`` if it is one of ``valid``, else a UsageError naming the valid ones.

    Where ``valid`` says what is wrong with a value (its ``problem``, as the env names'
    do of a variant's), the error says that.
    """
    if value not in valid:
        problem = getattr(valid, "problem", None)
        raise UsageError(
            problem(value) if problem else f"unknown {what} {value!r}; valid: {', '.join(valid)}"
        )
    return value


def finite_float(text: str) -> float:
    """A float flag's value; NaN and infinities are rejected."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


finite_float.__name__ = "finite float"  # argparse names the type in its error


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of dataclass ``cls``, on one line.

    Empty for a class whose source Python cannot find (defined in a REPL or a notebook, or
    in a module another of the same name shadows): its flags have no help then.
    """
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    tree = ast.parse(textwrap.dedent(source))
    body = tree.body[0].body
    docs = {}
    for stmt, after in zip(body, body[1:], strict=False):
        if (
            isinstance(stmt, ast.AnnAssign)
            and isinstance(stmt.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[stmt.target.id] = " ".join(after.value.value.split())
    return docs


_DEST = "config:"
"""Prefix of the namespace attributes of generated flags, apart from hand-written ones."""


def _flag(prefix: str, name: str) -> str:
    return f"--{prefix}{name.replace('_', '-')}"


def _optional(kind: object) -> object | None:
    """``X`` for an annotation ``X | None``, else None."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(kind)) == 2:
            return args[0]
    return None


def _parse_type(kind: object) -> Callable[[str], object]:
    values = literal_values(kind)
    if values is not None:
        named = {str(v).lower(): v for v in values}  # None is written none

        def choice(text: str):
            if text not in named:
                raise argparse.ArgumentTypeError(
                    f"must be one of {', '.join(named)}, got {text!r}"
                )
            return named[text]

        return choice
    if kind is float:
        return finite_float
    if kind in (int, str):
        return kind
    inner = _optional(kind)
    if inner is not None:
        parse = _parse_type(inner)

        def optional(text: str):
            return None if text.lower() == "none" else parse(text)

        optional.__name__ = f"{getattr(parse, '__name__', 'value')} or none"
        return optional
    raise TypeError(f"no command-line form for fields of type {kind!r}")


def add_config_arguments(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    defaults: object | None = None,
    prefix: str = "",
    exclude: Iterable[str] = (),
    aliases: dict[str, Sequence[str]] | None = None,
    deprecated: dict[str, str] | None = None,
    title: str | None = None,
) -> None:
    """One flag per field of dataclass ``cls`` (nested dataclasses under ``prefix.name.``).

    Flags are left out of the namespace unless given, so :func:`config_from_args` changes
    only what the command line names; ``defaults`` (an instance) is what --help shows.
    ``aliases`` maps a field's dotted name (``"cbfirl.weight"``) to further flags for it;
    ``deprecated`` maps a field's dotted name to its old flag, kept (hidden from --help)
    for one release: it sets the field with a one-line notice on stderr.
    """
    defaults = defaults if defaults is not None else cls()
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    summary = (cls.__doc__ or "").strip().splitlines()[0]
    flags_of = f"--{prefix}* " if prefix else ""
    group = parser.add_argument_group(title or f"{flags_of}{cls.__name__}: {summary}")
    skip = set(exclude)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        kind, value = hints[f.name], getattr(defaults, f.name)
        if dataclasses.is_dataclass(kind):
            add_config_arguments(
                parser, kind, defaults=value, prefix=f"{prefix}{f.name}.", aliases=aliases,
                deprecated=deprecated,
            )  # fmt: skip
            continue
        flags = [_flag(prefix, f.name), *(aliases or {}).get(f"{prefix}{f.name}", ())]
        options: dict = {
            "dest": f"{_DEST}{prefix}{f.name}",
            "default": argparse.SUPPRESS,
            "metavar": f.name.upper(),
        }
        if kind is bool:
            options["action"] = argparse.BooleanOptionalAction
            del options["metavar"]
        elif typing.get_origin(kind) is tuple:
            options.update(nargs="+", type=_parse_type(typing.get_args(kind)[0]))
        else:
            options["type"] = _parse_type(kind)
            if (values := literal_values(kind)) is not None:  # its values, in --help
                options["metavar"] = "{" + ",".join(str(v).lower() for v in values) + "}"
        shown = " ".join(map(str, value)) if isinstance(value, tuple) else value
        help_text = docs.get(f.name, "").replace("%", "%%")
        group.add_argument(*flags, help=f"{help_text} (default: {shown})", **options)
        if (old := (deprecated or {}).get(f"{prefix}{f.name}")) is not None:
            add_deprecated_flag(group, old, flags[0], **options)


def add_deprecated_flag(parser, old: str, new: str, **options) -> None:
    """``old``, hidden from --help, as flag ``new`` (same ``options``), with a notice.

    For one release after a flag is renamed: it sets what ``new`` sets and says on stderr,
    in one line, that it is now ``new``.
    """
    boolean = options.get("action") is argparse.BooleanOptionalAction
    options["action"] = _DeprecatedBool if boolean else _Deprecated
    parser.add_argument(old, help=argparse.SUPPRESS, new=new, **options)


class _Deprecated(argparse.Action):
    """A field's old flag: sets it as the new flag does, with a one-line notice."""

    def __init__(self, option_strings, dest, *, new: str, **kwargs) -> None:
        super().__init__(option_strings, dest, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        _notice_renamed(option_string, self.new)
        setattr(namespace, self.dest, values)


class _DeprecatedBool(argparse.BooleanOptionalAction):
    """A boolean field's old ``--flag`` / ``--no-flag``, with a one-line notice."""

    def __init__(self, option_strings, dest, *, new: str, **kwargs) -> None:
        super().__init__(option_strings, dest, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        negated = option_string.startswith("--no-")
        _notice_renamed(option_string, "--no-" + self.new[2:] if negated else self.new)
        super().__call__(parser, namespace, values, option_string)


def _notice_renamed(old: str, new: str) -> None:
    print(f"notice: {old} is now {new}; the old spelling goes in the next release",
          file=sys.stderr)  # fmt: skip


def given(args: argparse.Namespace, name: str) -> bool:
    """Whether the command line set the generated flag of field ``name`` (dotted)."""
    return f"{_DEST}{name}" in vars(args)


def given_flags(args: argparse.Namespace, prefix: str = "") -> list[str]:
    """The generated flags the command line set whose field's dotted name starts ``prefix``."""
    start = f"{_DEST}{prefix}"
    return [
        "--" + key[len(_DEST) :].replace("_", "-") for key in vars(args) if key.startswith(start)
    ]


def refuse_flags(args: argparse.Namespace, prefixes: Iterable[str], why: str) -> None:
    """A UsageError naming the first generated flag under ``prefixes`` the command line set.

    For the flags of a mode or method not in use, which would otherwise be ignored
    silently; ``why`` ends the message (``"are for --method cbfirl"``).
    """
    for prefix in prefixes:
        if found := given_flags(args, prefix):
            raise UsageError(f"{found[0]} {why}")


def config_from_args(args: argparse.Namespace, cls: type, base: object, prefix: str = ""):
    """``base`` with the fields that the command line set; a bad value is a UsageError."""
    given = vars(args)
    hints = typing.get_type_hints(cls)
    changes = {}
    for f in dataclasses.fields(cls):
        key = f"{_DEST}{prefix}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            inner = config_from_args(
                args, hints[f.name], getattr(base, f.name), f"{prefix}{f.name}."
            )
            if inner != getattr(base, f.name):
                changes[f.name] = inner
        elif key in given:
            value = given[key]
            changes[f.name] = tuple(value) if isinstance(value, list) else value
    try:
        config = dataclasses.replace(base, **changes)
    except ConfigError as e:
        raise UsageError(f"{_flag(prefix, e.field)} {e.message}") from None
    # a field only another's value reads (FLAG_NEEDS), set without it, would be ignored
    for name, (other, value) in getattr(cls, "FLAG_NEEDS", {}).items():
        if f"{_DEST}{prefix}{name}" in given and getattr(config, other) != value:
            raise UsageError(
                f"{_flag(prefix, name)} is read only with {_flag(prefix, other)} {value}"
            )
    return config
