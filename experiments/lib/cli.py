"""The shared entry of the command lines under experiments/: absl flags, one error convention.

A command module defines its flags in `define_flags()` (so that importing it defines none and several
commands can be imported by one process), a `main(argv)` that reads `flags.FLAGS`, and ends with

  if __name__ == '__main__':
    cli.run(main, define_flags)

`run` gives every command the same behaviour:
- bad input (a `ValueError`, the project's convention; a flag absl cannot parse; an unknown
  `--config.FIELD`; a missing `--config` file; unexpected positional arguments) is ONE line
  `error: ...` on stderr and exit status 2, never a traceback;
- an `OSError` (a file that cannot be read or written) is `error: <what> <path>: <reason>`, exit 2;
- Ctrl-C is one line and exit 130 (a command that wants to save its work catches KeyboardInterrupt
  first);
- SIGTERM (what schedulers, `kill` and preemptible machines send) is Ctrl-C: it runs the SIGINT handler
  in force (training's: stop after this step and save), or raises KeyboardInterrupt where there is
  none; a second one, like a second Ctrl-C, stops at once;
- a `--config` file that does not compile or raises while loading is one `error:` line naming the file
  and line;
- absl's and JAX's INFO logging is off (absl's default verbosity, WARNING); `--verbosity=0` brings it
  back; `--help` shows the command's module docstring and its flags, and exits 0;
- video writers (imageio-ffmpeg) start ffmpeg without a Python `preexec_fn`, so no fork of the
  multithreaded JAX process happens (JAX warns "os.fork() was called ..." at every such fork).

`call(module, argv)` runs a command inside the calling process (tests): same flags and parsing, but
errors propagate as exceptions; `run_captured(module, argv)` runs it in-process with the whole
convention (exit status, the `error:` line) and returns what it printed.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import sys
import threading
import traceback
import types
from typing import Any, Callable, Iterator, NamedTuple, Sequence

from absl import app, flags
from ml_collections import config_flags

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

# absl's help flags print the usage and exit with status 1 (app.HelpFlag and its kin); asking for help
# is no failure.
HELP_FLAGS = ('help', '?', 'helpshort', 'helpfull', 'helpxml')

Main = Callable[[list[str]], Any]


def no_positional(argv: Sequence[str]) -> None:
  """Bad input unless the command line had no positional arguments (argv[0] is the program)."""
  if len(argv) > 1:
    raise ValueError(f'unexpected arguments {list(argv[1:])}; flags take the form --name=value.')


def os_error_message(e: OSError) -> str:
  """`<what> <path>: <reason>` for an OSError, e.g. `cannot access /x/results.json: No such file or
  directory`; an error without a path (or with its own message, as `FileNotFoundError('no dataset at
  ...')`) is its message."""
  reason = e.strerror or str(e)
  if e.filename is not None and e.filename2 is not None:
    return f'cannot move {e.filename} to {e.filename2}: {reason}'
  if e.filename is not None:
    return f'cannot access {e.filename}: {reason}'
  return reason


def _fail(message: str) -> None:
  print(f'error: {message}', file=sys.stderr)
  sys.exit(EXIT_BAD_INPUT)


def _one_line(text: str) -> str:
  return '; '.join(line.strip() for line in str(text).strip().splitlines() if line.strip())


def _config_override_error(e: Exception, argv: Sequence[str]) -> str | None:
  """The one-line message for an unknown `--NAME.FIELD=...` override (ml_collections raises a KeyError
  or AttributeError whose text is the field's repr and its "Did you mean" hint), or None when `e` is
  not one: then it is a bug and propagates."""
  text = e.args[0] if e.args else ''
  if isinstance(text, BaseException):  # AttributeError(KeyError(...))
    text = text.args[0] if text.args else ''
  key = re.search(r"'([^'\\]+)'", str(text))
  if key is None:
    return None
  field = key.group(1)
  overrides = [a.split('=', 1)[0].lstrip('-') for a in argv if re.match(r'^--?\w+\.', a)]
  flag = next((o for o in overrides if field in o.split('.')[1:]), None)
  if flag is None:
    return None
  hint = re.search(r'Did you mean "([^"]+)"', str(text))
  suffix = f'; did you mean "{hint.group(1)}"?' if hint else '; --helpfull lists the config fields.'
  return f'--{flag}: the config has no field {field!r}{suffix}'


def _config_file_paths(fv: flags.FlagValues, argv: Sequence[str]) -> dict[str, str]:
  """{flag name: the file} of every ml_collections config-file flag (`--config=FILE[:ARGS]`)."""
  out = {}
  for name in list(fv):
    flag = fv[name]
    if not isinstance(getattr(flag, 'parser', None), config_flags.config_flags.ConfigFileFlagParser):
      continue
    given = [a.split('=', 1)[1] for a in argv if a.startswith((f'--{name}=', f'-{name}='))]
    path = (given[-1] if given else flag.default) or ''
    if isinstance(path, str) and path:
      out[name] = path.split(':', 1)[0]
  return out


def _config_file_error(e: Exception, fv: flags.FlagValues, argv: Sequence[str]) -> str | None:
  """The one-line message for a config file that does not compile (SyntaxError) or raises while it is
  loaded (`--config: FILE line N: ZeroDivisionError: ...`), or None when `e` did not come from one."""
  files = {os.path.realpath(p): name for name, p in _config_file_paths(fv, argv).items()}
  if isinstance(e, SyntaxError) and e.filename and os.path.realpath(e.filename) in files:
    name = files[os.path.realpath(e.filename)]
    return f'--{name}: {e.filename} line {e.lineno}: {type(e).__name__}: {e.msg}'
  frames = [f for f in traceback.extract_tb(e.__traceback__) if os.path.realpath(f.filename) in files]
  if not frames:
    return None
  last = frames[-1]
  name = files[os.path.realpath(last.filename)]
  return f'--{name}: {last.filename} line {last.lineno}: {type(e).__name__}: {_one_line(e)}'


def _check_config_files(fv: flags.FlagValues, argv: Sequence[str]) -> None:
  """A `--config=FILE` (any ml_collections config-file flag) that does not exist as one ValueError
  (ml_collections defers the failure to the first use of the config, with a traceback)."""
  for name, path in _config_file_paths(fv, argv).items():
    if not os.path.exists(path):
      raise ValueError(f'--{name}: config file {path} does not exist.')


def _define_and_parse(
  define_flags: Callable[[], None] | None, argv: list[str], module_name: str | None = None
) -> list[str]:
  """Defines the command's flags and parses `argv` (argv[0] the program); returns the positional
  arguments as absl passes them to main. Raises ValueError for bad input.

  absl's --help lists the flags of the module named argv[0]; a command run from a dispatcher (`python -m
  experiments.bench NAME`) defines them in `module_name`, so they are made key flags of argv[0] too."""
  app.define_help_flags()  # --help, --helpfull (absl defines them only inside app.run otherwise)
  try:
    if define_flags is not None:
      define_flags()
    if module_name and module_name != '__main__':
      for flag in flags.FLAGS.flags_by_module_dict().get(module_name, []):
        flags.FLAGS.register_key_flag_for_module(argv[0], flag)
    rest = flags.FLAGS(argv)
  except SystemExit as e:
    if e.code == 1 and _asks_for_help(argv):  # absl printed the usage asked for
      raise SystemExit(0) from None
    raise
  except flags.Error as e:
    raise ValueError(_one_line(e)) from e
  except (KeyError, AttributeError) as e:
    message = _config_override_error(e, argv) or _config_file_error(e, flags.FLAGS, argv)
    if message is None:
      raise
    raise ValueError(message) from e
  except Exception as e:  # a --config file that does not compile, or raises while it is loaded
    message = _config_file_error(e, flags.FLAGS, argv)
    if message is None:
      raise
    raise ValueError(message) from None
  _check_config_files(flags.FLAGS, argv)
  if flags.FLAGS['verbosity'].using_default_value:
    # app.run raises absl's default to INFO: JAX's backend probing, MuJoCo's device lines, orbax's
    # saves. WARNING unless --verbosity says otherwise (--verbosity=0: INFO).
    flags.FLAGS.verbosity = -1
  return rest


def _asks_for_help(argv: Sequence[str]) -> bool:
  """Whether the command line holds one of absl's help flags (before a `--`)."""
  for a in argv[1:]:
    if a == '--':
      return False
    if a.startswith('-') and a.lstrip('-').split('=', 1)[0] in HELP_FLAGS:
      return True
  return False


def _sigterm_as_ctrl_c(signum, frame) -> None:
  """SIGTERM handler of a command: what Ctrl-C does. The SIGINT handler in force runs (training's asks
  the loop to stop after its step and save; a second signal stops at once); where SIGINT has Python's
  default (or no) handler, KeyboardInterrupt is raised, the path every command already takes on Ctrl-C."""
  handler = signal.getsignal(signal.SIGINT)
  if callable(handler) and handler is not signal.default_int_handler:
    handler(signum, frame)
    return
  raise KeyboardInterrupt('terminated (SIGTERM)')


@contextlib.contextmanager
def _sigterm_is_ctrl_c() -> Iterator[None]:
  """Installs _sigterm_as_ctrl_c for the block (main thread only; the previous handler comes back). A
  command that sets its own SIGTERM handler inside (experiments.queue) keeps it."""
  if threading.current_thread() is not threading.main_thread():
    yield
    return
  previous = signal.signal(signal.SIGTERM, _sigterm_as_ctrl_c)
  try:
    yield
  finally:
    signal.signal(signal.SIGTERM, previous)


def _no_fork_for_ffmpeg() -> None:
  """imageio-ffmpeg starts ffmpeg with `preexec_fn=os.setpgrp` (so that a Ctrl-C reaches Python only),
  which makes subprocess fork the process and run Python in the child: in a process where JAX runs
  threads, that fork can deadlock, and JAX warns "os.fork() was called ..." at each one. Its documented
  switch turns the preexec_fn off (ffmpeg then starts by vfork/exec, and a terminal Ctrl-C reaches it
  too: the command stops either way, and its videos are written atomically)."""
  os.environ.setdefault('IMAGEIO_FFMPEG_NO_PREVENT_SIGINT', '1')


def _usage_doc(main: Main) -> None:
  """absl prints `sys.modules['__main__'].__doc__` for --help; the command's own module docstring is the
  one to print (experiments.bench runs a benchmark module from its dispatcher)."""
  doc = getattr(main, '__globals__', {}).get('__doc__')
  if doc and '__main__' in sys.modules:
    sys.modules['__main__'].__doc__ = doc


def run(
  main: Main,
  define_flags: Callable[[], None] | None = None,
  argv: Sequence[str] | None = None,
  on_parsed: Callable[[], None] | None = None,
) -> None:
  """Runs a command line: defines its flags, parses the process's arguments (or `argv`, argv[0] the
  program), calls main(positional argv) under absl, and applies the error convention of the module
  docstring. Exits with main's return value when it is an int (absl's convention), else 0.
  `on_parsed` is called once the flags are parsed (run_captured notes the command's flags there)."""
  argv = list(sys.argv if argv is None else argv)
  _usage_doc(main)
  _no_fork_for_ffmpeg()
  saved_argv, sys.argv = sys.argv, argv  # ml_collections reads --config.FIELD overrides from sys.argv
  try:
    try:
      rest = _define_and_parse(define_flags, argv, getattr(main, '__module__', None))
    except ValueError as e:
      _fail(f'{e} (--help lists the flags)')
    except OSError as e:
      _fail(os_error_message(e))
  finally:
    sys.argv = saved_argv
  if on_parsed is not None:
    on_parsed()

  def guarded(args: list[str]) -> int | None:
    try:
      out = main(args)
      # absl exits with main's value: an int is the status; anything else (experiments.eval returns
      # its results dict) would be printed to stderr with status 1, so it means success here.
      return out if isinstance(out, int) and not isinstance(out, bool) else None
    except app.UsageError as e:
      _fail(f'{e} (--help lists the flags)')
    except ValueError as e:
      _fail(str(e))
    except OSError as e:
      _fail(os_error_message(e))
    except KeyboardInterrupt as e:  # e.g. act_jax.training.TrainingInterrupted says where a rerun resumes
      print(str(e) or 'interrupted', file=sys.stderr)
      sys.exit(EXIT_INTERRUPTED)

  with _sigterm_is_ctrl_c():
    app.run(guarded, argv=argv, flags_parser=lambda _: rest)


@contextlib.contextmanager
def _command_flags() -> Iterator[Callable[[], None]]:
  """Scope of one in-process command: the flags it defines (its own and the `--config.FIELD`
  overrides ml_collections adds while parsing) are removed when the block ends, so that another
  command can run next; libraries imported by main keep theirs (grain's). Yields `parsed()`, to call
  once the command's flags are parsed (until then every new flag counts as the command's)."""
  fv = flags.FLAGS
  app.define_help_flags()  # once per process: they stay defined
  before = set(fv)
  was_parsed = fv.is_parsed()
  ours: set[str] = set()
  try:
    yield lambda: ours.update(set(fv) - before)
  finally:
    for name in ours or set(fv) - before:
      if name in fv:
        delattr(fv, name)
    if not was_parsed:
      fv.unparse_flags()


def call(module: types.ModuleType, argv: Sequence[str] = ()) -> Any:
  """Runs command `module` (its define_flags and main) in this process with command-line arguments
  `argv` (without the program name) and returns main's value. Errors propagate (bad input as
  ValueError); the command's flags are removed afterwards, so that another command can run next."""
  full = [module.__name__, *argv]
  saved_argv, sys.argv = sys.argv, full
  try:
    with _command_flags() as parsed:
      rest = _define_and_parse(getattr(module, 'define_flags', None), full)
      parsed()
      return module.main(rest)
  finally:
    sys.argv = saved_argv


class Completed(NamedTuple):
  """What `run_captured` saw: the exit status and the text written to stdout and stderr."""

  returncode: int
  stdout: str
  stderr: str


def run_captured(module: types.ModuleType, argv: Sequence[str] = ()) -> Completed:
  """Runs command `module` through `run` in this process, as `python -m module argv...` would, and
  returns its exit status and output. The whole error convention applies (one `error:` line, exit 2),
  without the seconds a new interpreter spends importing JAX, MuJoCo and Flax. The command's flags are
  removed afterwards, as in `call`."""
  out, err = io.StringIO(), io.StringIO()
  code: Any = 0
  try:
    with _command_flags() as parsed, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
      run(module.main, getattr(module, 'define_flags', None), argv=[module.__name__, *argv], on_parsed=parsed)
  except SystemExit as e:
    code = e.code
  status = code if isinstance(code, int) else (0 if code is None else 1)
  return Completed(status, out.getvalue(), err.getvalue())


def require_dataset(path: str) -> None:
  """Bad-input check shared by the diagnostics that read a collected dataset (--dataset=DIR)."""
  if not os.path.exists(path):
    raise ValueError(
      f'dataset directory {path!r} does not exist; pass --dataset=DIR written by '
      'python -m experiments.collect.'
    )
