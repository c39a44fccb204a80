"""Command-line argument helpers shared by every command (the ``jaxshield`` CLI, the
paper reproduction, the studies, the benchmarks).

A user's mistake on a command line ends in one line on stderr and exit status 2, never
a traceback: :class:`Parser` raises :class:`UsageError` instead of exiting, and the
value parsers below name what they expected.

>>> positive_int("3")
3
>>> int_list("2,4")
[2, 4]
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
from collections.abc import Callable, Sequence


class UsageError(Exception):
    """A user mistake: reported in one line, exit status 2."""


class DefaultsFormatter(argparse.HelpFormatter):
    """Help that ends every option's line with its default, a list as the option takes
    it (space-separated where it takes several values, else comma-separated); options
    with no default (None) or off by default (a flag) show none."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if (not action.option_strings or "%(default)" in text or d is None or d is False
                or d is argparse.SUPPRESS):
            return text
        if isinstance(d, list | tuple):
            several = action.nargs in ("+", "*") or isinstance(action.nargs, int)
            shown = (" " if several else ",").join(map(str, d))
        else:
            shown = str(d)
        return f"{text} (default: {shown.replace('%', '%%')})".lstrip()


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors raise :class:`UsageError` (one line, exit 2) and
    whose help shows every default (:class:`DefaultsFormatter`)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        raise UsageError(f"{self.prog}: error: {message}")


def path(text: str) -> str:
    """A file or folder path as given, a leading ``~`` expanded to the home folder as a
    shell would: quoted (``--out '~/runs'``) it reaches the program as it is, and a
    folder literally named ``~`` is never what was meant.

    >>> path("~/runs") == os.path.join(os.path.expanduser("~"), "runs"), path("a/~b")
    (True, 'a/~b')
    """
    return os.path.expanduser(text)


def bounded_int(text: str, lo: int, what: str, hi: int | None = None,
                above: str = "") -> int:
    """``int(text)`` if it is ``>= lo`` (and, with ``hi``, ``<= hi``), else an
    ``ArgumentTypeError`` naming ``what`` (and ``above``, said of a value over ``hi``)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"expected {what}, got {v}")
    if hi is not None and v > hi:
        raise argparse.ArgumentTypeError(f"expected {what}{above}, got {v}")
    return v


def positive_int(text: str) -> int:
    return bounded_int(text, 1, "a positive integer")


def seed_count(text: str) -> int:
    """``--seeds``: an integer from 1 to :data:`jaxshield.catalog.MAX_SEEDS`."""
    from jaxshield.catalog import MAX_SEEDS

    return bounded_int(text, 1, f"an integer from 1 to {MAX_SEEDS:,}", MAX_SEEDS,
                       " (sweep more as several runs)")


# The most devices ``--cpu-devices`` splits the CPU into: each is a share of its cores,
# and XLA takes seconds per thousand to make them (ten thousand: about half a minute).
MAX_CPU_DEVICES = 1024


def cpu_device_count(text: str) -> int:
    """``--cpu-devices``: an integer from 1 to :data:`MAX_CPU_DEVICES`."""
    return bounded_int(text, 1, f"an integer from 1 to {MAX_CPU_DEVICES}", MAX_CPU_DEVICES,
                       " (devices sharing this machine's cores)")


def nonnegative_int(text: str) -> int:
    return bounded_int(text, 0, "an integer >= 0")


def int_list(text: str) -> list[int]:
    """Comma-separated integers, none of them empty."""
    items = [x.strip() for x in text.split(",")]
    try:
        if "" in items:
            raise ValueError
        return [int(x) for x in items]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None


class OneList(argparse.Action):
    """The action of an option that takes a comma-separated list: given twice, it is
    refused (argparse would keep the last list, and drop the values of the first
    without a word)."""

    def __call__(self, parser, namespace, values, option_string=None):
        given = getattr(parser, "_lists_given", None)
        if given is None or given[0] is not namespace:  # a fresh parse
            given = (namespace, set())
            parser._lists_given = given
        if self.dest in given[1]:
            both = ",".join(map(str, [*getattr(namespace, self.dest), *values]))
            parser.error(f"argument {option_string}: given twice; give all its values in "
                         f"one, comma-separated ({option_string} {both})")
        given[1].add(self.dest)
        setattr(namespace, self.dest, values)


def str_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
    """A parser of comma-separated names, each one of ``choices``."""
    def parse(text: str) -> list[str]:
        items = [x.strip() for x in text.split(",")]
        bad = [x for x in items if x not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(
                f"invalid choice {', '.join(map(repr, bad)) or repr(text)} (choose from "
                f"{', '.join(choices)})")
        return items
    return parse


def writable_folder(path: str, prog: str = "jaxshield") -> str:
    """Create ``path`` if needed and check that files can be written in it."""
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):  # a fresh name: processes never collide
            pass
    except OSError as e:
        # the path, or a folder on the way to it, is a file or a link to nothing
        ways = _ancestors(path)
        file = next((p for p in ways if os.path.isfile(p)), None)
        dangling = next((p for p in ways if os.path.islink(p) and not os.path.exists(p)), None)
        why = (f"{file!r} is a file, not a folder" if file is not None
               else f"{dangling!r} is a link to nothing" if dangling is not None
               else e.strerror or e)
        raise UsageError(f"{prog}: error: cannot write to {path!r}: {why}") from None
    return path


def _ancestors(path: str) -> list[str]:
    """``path`` and the folders above it, nearest first, as written (a ``..`` is not
    resolved away): ``a/b/c -> [a/b/c, a/b, a]``."""
    out, path = [], path.rstrip(os.sep) or path
    while path and path not in out:
        out.append(path)
        path = os.path.dirname(path)
    return out


def in_options(message: str, options: dict[str, str]) -> str:
    """A :class:`jaxshield.Config` error in a command line's words: each field it names
    that ``options`` maps (``field -> option``) as the option that sets it.

    >>> in_options("Config.thresh=40 is invalid: must be <= memory (8)",
    ...            {"thresh": "--thresh", "memory": "--memory"})
    '--thresh 40 is invalid: must be <= --memory (8)'
    >>> in_options("depth=40 is invalid: … more than the 1.0 GiB available; lower depth",
    ...            {"depth": "--depth"})
    '--depth 40 is invalid: … more than the 1.0 GiB available; lower --depth'
    >>> in_options("holds another run (depth 1 there, 2 asked; total_steps 40 there, 60 asked)",
    ...            {"depth": "--depth", "total_steps": "--steps"})
    'holds another run (--depth 1 there, 2 asked; --steps 40 there, 60 asked)'
    """
    for field, option in options.items():
        # ``Config.field=`` anywhere; ``field=`` first (a memory check's)
        message = re.sub(rf"(?:\bConfig\.|^){field}=", f"{option} ", message)
        message = re.sub(rf"(<=|\blower) {field}\b", rf"\1 {option}", message)
        # a stored run's difference: ``field X there, Y asked``
        message = re.sub(rf"(^|; |\(){field} (?=[^;()]*? there, )", rf"\1{option} ", message)
    return message


# Fields a preset sets and no option does. Seeds that do not fit in memory name the
# largest part of a seed's runner: when that is one of these, a command can only run
# fewer seeds per device (or, where it has the option, choose another preset).
PRESET_FIELDS = ("buffer_size", "hidden")


def in_command_words(message: str, options: dict[str, str], spreads: bool = True) -> str:
    """A configuration's error in a command's words: the fields its ``options`` set
    named as those options (:func:`in_options`), and a memory error naming a field only
    the preset sets said as what the command can change: fewer seeds, spread over
    devices by ``--cpu-devices`` where the command does that (``spreads``), or another
    ``--preset`` where it has the option. A depth whose seeds' trees do not fit says
    fewer seeds with the same options.

    >>> said = in_command_words("buffer_size=100000 is invalid: 9 seeds' replay, history "
    ...                         "and network need about 4.0 GiB, more than the 1.0 GiB "
    ...                         "available; lower buffer_size or run fewer seeds on a device",
    ...                         {"preset": "--preset"})
    >>> said.split(": ")[0], said.split("; ")[1].split(" (")[0]
    ('--seeds 9 is invalid', 'run fewer seeds on a device')
    >>> "(the preset's buffer_size is 100000)" in said, said.endswith("another --preset")
    (True, True)
    >>> in_command_words("depth=20 is invalid: … for 64 seeds, …; lower depth or run fewer "
    ...                  "seeds on a device", {"depth": "--depth"}).split("; ")[1]
    'lower --depth or run fewer seeds on a device (--seeds, --cpu-devices)'
    """
    message = in_options(message, options)
    fields = "|".join(PRESET_FIELDS)
    m = re.match(rf"^({fields})=(.+?) is invalid: ((\d+) seeds'|one seed's)(.*); lower "
                 rf"\1( or run fewer seeds on a device)?$", message)
    fewer = ("run fewer seeds on a device (--seeds, --cpu-devices)" if spreads
             else "run fewer seeds (--seeds)")
    if m is None:  # a depth: fewer seeds said with the options that give them
        tail = " or run fewer seeds on a device"
        if not message.endswith(tail):
            return message
        return f"{message[:-len(tail)]} or {fewer}"
    field, value, whose, count, why, _ = m.groups()
    said = f"{whose}{why} (the preset's {field} is {value})"
    presets = "--preset" in options.values()
    if count is None:  # one seed: only another preset
        return f"one seed is too large here: {said}" + ("; choose another --preset"
                                                        if presets else "")
    return (f"--seeds {count} is invalid: {said}; {fewer}"
            + (" or choose another --preset" if presets else ""))


def host_port(text: str) -> str:
    """``HOST:PORT`` with a port in ``[1, 65535]`` (an IPv6 host in brackets)."""
    host, _, port = text.rpartition(":")
    if not host.strip("[]") or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (a port in 1-65535), got {text!r}")
    return text


def split_host_port(text: str) -> tuple[str, int]:
    """``"host:1234" -> ("host", 1234)``; ``"[::1]:1234" -> ("::1", 1234)``."""
    host, _, port = text.rpartition(":")
    return host.strip("[]"), int(port)


def wait_for_port(address: str, timeout: float, prog: str = "jaxshield") -> None:
    """Return once something listens at ``address`` (``HOST:PORT``), or raise a
    :class:`UsageError` after ``timeout`` seconds: a process that joins a coordinator
    which is not there fails in one line, not in an abort of the runtime."""
    import socket
    import time

    host, port = split_host_port(address)
    try:
        socket.getaddrinfo(host, port)
    except OSError:
        raise UsageError(f"{prog}: error: --coordinator {address!r}: unknown host "
                         f"{host!r}") from None
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, port), timeout=min(2.0, timeout)):
                return
        except OSError as e:
            if time.monotonic() >= deadline:
                raise UsageError(f"{prog}: error: nothing answers at --coordinator "
                                 f"{address!r} after {timeout:g} s ({e.strerror or e}); "
                                 "start process 0 first, or raise --join-timeout") from None
            time.sleep(0.2)


def gather_processes(address: str, others: int, timeout: float,
                     prog: str = "jaxshield") -> None:
    """Process 0's side of :func:`wait_for_port`: listen at ``address``'s port until the
    ``others`` processes have knocked (each connects once, then closes), or raise a
    :class:`UsageError` after ``timeout`` seconds. Only then does process 0 start JAX's
    coordination service, which would abort the whole process, with a C++ stack trace,
    if a process never came."""
    import socket
    import time

    _, port = split_host_port(address)
    try:
        if socket.has_dualstack_ipv6():
            srv = socket.create_server(("", port), family=socket.AF_INET6, reuse_port=False,
                                       dualstack_ipv6=True)
        else:
            srv = socket.create_server(("", port))
    except OSError as e:
        raise UsageError(f"{prog}: error: process 0 cannot listen on port {port} of "
                         f"--coordinator {address!r} ({e.strerror or e})") from None
    deadline, came = time.monotonic() + timeout, 0
    with srv:
        while came < others:
            srv.settimeout(max(deadline - time.monotonic(), 0.01))
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                raise UsageError(f"{prog}: error: {came} of the {others} other processes "
                                 f"reached --coordinator {address!r} within {timeout:g} s; "
                                 "start them all, or raise --join-timeout") from None
            with conn:  # the knocker closes first, so the port is free again at once
                conn.settimeout(2.0)
                try:
                    conn.recv(1)
                except OSError:
                    pass
            came += 1


# The longest wait a timeout may ask for: JAX's distributed client takes whole seconds
# as an int32.
MAX_SECONDS = 2**31 - 1


def positive_seconds(text: str) -> float:
    """A number of seconds ``> 0``, at most :data:`MAX_SECONDS`."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0 < v <= MAX_SECONDS:
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0 and at most "
                                         f"{MAX_SECONDS}, got {text!r}")
    return v


def cpu_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def split_cpu(devices: int, prog: str, required: bool = True) -> bool:
    """Split the CPU into ``devices`` XLA devices, which only works before JAX's backend
    starts: ``-> True`` when it was split. Once the backend has started (a command run
    in-process) the devices stay as they are: a ``UsageError`` when ``required`` (the
    user asked for ``--cpu-devices``), else ``False``."""
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", devices)
    except RuntimeError:  # the backend has started
        if required:
            raise UsageError(f"{prog}: error: --cpu-devices must be given before JAX "
                             "starts; run the command in a fresh process") from None
        return False
    return True
