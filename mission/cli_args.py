"""The ``towline`` command line's argument types and checks (issue 7): each bad argument is one line naming the
argument and what is allowed, exit 2 (``ScenarioError``, printed by ``mission.cli.main``)."""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

from towline.scenario import ScenarioError
from towline.wiring import parse_serial_url


class Parser(argparse.ArgumentParser):
    """argparse with its error as one line (the CLI contract): ``towline: error: PROG: MESSAGE``."""

    def error(self, message: str):
        self.exit(2, f"towline: error: {self.prog}: {message} (see {self.prog} --help)\n")


def arg_type(parse, ok, expected: str):
    """An argparse type: ``parse(text)`` that must satisfy ``ok``, else "expected EXPECTED, got 'TEXT'"."""

    def check(text: str):
        try:
            x = parse(text)
        except ValueError:
            x = None
        if x is None or not ok(x):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return x

    return check


def positive(what: str):
    return arg_type(float, lambda x: math.isfinite(x) and x > 0.0, f"{what} > 0")


seconds = positive("a number of seconds")


finite = arg_type(float, math.isfinite, "a finite number")


count = arg_type(int, lambda n: n >= 1, "a whole number >= 1")


port = arg_type(int, lambda n: 1 <= n <= 65535, "a UDP port 1..65535")


_MAVSDK_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout", "serial")


_PYMAVLINK_SCHEMES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")


def _check_host_port(option: str, url: str, rest: str, allowed: str) -> None:
    host, sep, port = rest.rpartition(":")
    if not sep or not host or _port_or_none(port) is None:
        raise ScenarioError(option, "url", f"{url!r} needs HOST:PORT with a port 1..65535; allowed: {allowed}")


def _port_or_none(text: str) -> int | None:
    try:
        p = int(text)
    except ValueError:
        return None
    return p if 1 <= p <= 65535 else None


def check_vehicle_url(url: str) -> str:
    """A MAVSDK connection URL: ``udpin://HOST:PORT``, ``udpout://``, ``tcpin://``, ``tcpout://``
    or ``serial://DEVICE:BAUD`` (``serial_device``)."""
    allowed = "udpin://0.0.0.0:14540, udpout://HOST:PORT, tcpin://, tcpout://, serial:///dev/ttyAMA0:921600"
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in _MAVSDK_SCHEMES:
        raise ScenarioError("--vehicle", "url", f"{url!r}: scheme must be one of {', '.join(_MAVSDK_SCHEMES)} "
                                                f"(e.g. {allowed})")  # fmt: skip
    if scheme == "serial":
        serial_device(url, "--vehicle")
    else:
        _check_host_port("--vehicle", url, rest, allowed)
    return url


def serial_device(url: str, flag: str) -> tuple[str, int]:
    """``serial://DEVICE:BAUD`` of ``flag`` -> (DEVICE, BAUD), the device there; a ScenarioError otherwise."""
    try:
        device, baud = parse_serial_url(url)
    except ValueError as e:
        raise ScenarioError(flag, "url", str(e)) from None
    if not Path(device).exists():
        raise ScenarioError(flag, "url", f"{url!r}: no such serial device {device}")
    return device, baud


def check_connect_url(url: str) -> str:
    """A pymavlink connection string: ``udpin:HOST:PORT`` (``udpout``, ``udp``, ``udpbcast``,
    ``tcp``, ``tcpin``) or a serial device path."""
    allowed = "udpin:0.0.0.0:14550, udpout:HOST:PORT, tcp:HOST:PORT, or a serial device such as /dev/ttyUSB0"
    if url.upper().startswith("COM"):  # a Windows serial port: nothing to check here
        return url
    if url.startswith("/"):  # a serial device, optionally DEVICE,BAUD
        if not Path(url.split(",")[0]).exists():
            raise ScenarioError("--connect", "url", f"{url!r}: no such serial device; allowed: {allowed}")
        return url
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in _PYMAVLINK_SCHEMES:
        raise ScenarioError("--connect", "url", f"{url!r}: expected one of {allowed}")
    _check_host_port("--connect", url, rest, allowed)
    return url


def udp_url(url: str, flag: str, default_port: int) -> tuple[str, int]:
    """``udp://[HOST]:PORT`` of a receiving link -> (HOST, PORT): HOST the address to bind (empty or 0.0.0.0:
    every address, which receives broadcasts) or a multicast group to join."""
    scheme, sep, rest = url.partition("://")
    host, _, port_text = rest.rpartition(":")
    port = _port_or_none(port_text) if sep and scheme == "udp" and ":" in rest else None
    if port is None:
        raise ScenarioError(flag, "url", f"{url!r}: expected udp://:PORT, or udp://HOST:PORT with HOST an address "
                                         f"to bind or a multicast group; a port 1..65535 "
                                         f"(default udp://:{default_port})")  # fmt: skip
    return host or "0.0.0.0", port


def faults(texts: list[str], allowed_streams: tuple[str, ...], where: str, autopilot: str = "embedded"):
    """Parse --fault arguments; a stream this command does not apply is an error naming who does."""
    from towline.faults import parse_fault_specs

    specs = parse_fault_specs(texts)
    if autopilot != "embedded" and "vehicle" in specs:
        raise ScenarioError("--fault", "stream", "vehicle: faults act on the embedded autopilot's links; "
                                                 "with --autopilot px4 use payload: faults")  # fmt: skip
    for name in specs:
        if name not in allowed_streams:
            raise ScenarioError("--fault", "stream", f"{name!r} faults are not applied by {where}; "
                                                     f"allowed here: {', '.join(allowed_streams)}")  # fmt: skip
    return specs


def check_out(out: Path) -> Path:
    """--out must be (or be creatable as) a directory: say so before anything is printed or started."""
    p = out
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise ScenarioError(str(out), "--out", f"{p} is not a directory; give a directory to write into")
    try:  # writable? (a read-only mount, no permission): found out now, not after the work (issue 15)
        tempfile.TemporaryFile(dir=p).close()
    except OSError as exc:
        raise ScenarioError(str(out), "--out", f"{p} is not writable ({exc.strerror}); give a directory to "
                                               "write into") from None  # fmt: skip
    return out


def three_floats(text: str, flag: str, what: str = "three finite numbers N,E,D") -> list[float]:
    """``N,E,D`` (or X,Y,Z) of a command-line flag: three finite numbers, or a ScenarioError naming ``flag``."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(a) for a in v):
        raise ScenarioError(flag, flag.lstrip("-"), f"expected {what}, got {text!r}")
    return v


def axis(text: str):
    v = three_floats(text, "--axis", "three comma-separated numbers, not all zero")
    if not any(v):
        raise ScenarioError("--axis", "axis", f"expected three comma-separated numbers, not all zero, got {text!r}")
    return v


def port_plan(text: str | None) -> dict:
    """``--ports`` (towline run with a moved port plan, mission.run.RunPorts): ServerOptions fields as JSON."""
    if not text:
        return {}
    from mission.run import RunPorts

    names = set(RunPorts().server_options())  # the ServerOptions fields towline run moves

    def port_ok(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and 0 < v < 65536

    try:
        plan = json.loads(text)
        if not isinstance(plan, dict):
            raise TypeError
        bad = [k for k, v in plan.items() if k not in names or not (
            port_ok(v) if not k.endswith("_dest") else
            isinstance(v, list) and len(v) == 2 and isinstance(v[0], str) and port_ok(v[1]))]  # fmt: skip
        bad += [f"{k} (missing)" for k in sorted(names - set(plan))]
    except (ValueError, TypeError, AttributeError):
        bad = ["(not a JSON object)"]
    if bad:
        raise ScenarioError("--ports", "ports", f"bad {', '.join(map(str, bad))}; expected a JSON object with every "
                                                f"one of {', '.join(sorted(names))}: ports 1..65535, the *_dest "
                                                "ones [HOST, PORT]")  # fmt: skip
    return {k: tuple(v) if isinstance(v, list) else v for k, v in plan.items()}


def run_ports(text: str | None):
    """``towline run --ports JSON``: the run's whole port plan moved (``mission.run.RunPorts`` fields), so a
    test or a second run on one machine never touches the standard SITL ports."""
    if text is None:
        return None
    from dataclasses import fields

    from mission.run import RunPorts

    names = [f.name for f in fields(RunPorts)]
    try:
        d = json.loads(text)
        if not isinstance(d, dict):
            raise TypeError
        bad = [k for k in d if k not in names or not isinstance(d[k], int) or isinstance(d[k], bool)
               or not 0 < d[k] < 65536]  # fmt: skip
        bad += [f"{k} (missing: a partial plan would put the rest on the standard ports)" for k in names if k not in d]
    except (ValueError, TypeError, AttributeError):
        bad = ["(not a JSON object)"]
    if bad:
        raise ScenarioError("--ports", "ports", f"bad {', '.join(map(str, bad))}; expected a JSON object of ports "
                                                f"1..65535 with every key of {', '.join(names)}")  # fmt: skip
    return RunPorts(**d)


def outage(text: str) -> tuple[float, float]:
    """``T:D`` -> (T, D), mission seconds."""
    try:
        a, d = (float(v) for v in text.split(":"))
    except ValueError:
        a = d = float("nan")
    if not (a >= 0.0 and d > 0.0):
        raise ScenarioError("--stream-outage", "stream-outage", f"expected T:D with T >= 0 and D > 0 s, got {text!r}")
    return a, d


def host_port(text: str, what: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ScenarioError(what, what.lstrip("-"), f"expected HOST:PORT, e.g. 127.255.255.255:14652, got {text!r}")
    return host, int(port)
