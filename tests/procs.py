"""Process helpers for tests that start real OS processes: start in own session, stop by PID, inspect sockets."""

from __future__ import annotations

import os
import socket
import subprocess
from pathlib import Path

from runtime.supervisor import start_process, stop_process_groups
from runtime.transport import free_base_port  # noqa: F401 - re-exported for the tests

REPO = Path(__file__).resolve().parents[1]


def start(args: list[str], log_path: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    return start_process(args, log_path, env)


def mimir(*args: str) -> list[str]:
    return ["-m", "mimir", *args]


def stop(procs: list[subprocess.Popen], timeout_s: float = 5.0) -> None:
    """SIGTERM every process group, then SIGKILL what is left; reap all."""
    stop_process_groups(procs, timeout_s)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    fd_dir = f"/proc/{pid}/fd"
    try:
        for fd in os.listdir(fd_dir):
            try:
                target = os.readlink(os.path.join(fd_dir, fd))
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except OSError:
        pass
    return inodes


def hex_ip(ip_hex: str) -> str:
    """An address as /proc/net/{tcp,udp}[6] writes it (hex, host byte order per 32-bit word), as text."""
    if len(ip_hex) == 8:
        return socket.inet_ntop(socket.AF_INET, bytes.fromhex(ip_hex)[::-1])
    raw = bytes.fromhex(ip_hex)
    return socket.inet_ntop(socket.AF_INET6, b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4)))


def is_loopback(ip: str) -> bool:
    return ip.startswith("127.") or ip == "::1" or ip.startswith("::ffff:127.")


def _hex_addr(addr: str) -> str:
    ip_hex, port_hex = addr.split(":")
    return f"{hex_ip(ip_hex)}:{int(port_hex, 16)}"


def inet_sockets(pid: int) -> list[tuple[str, str, str, str]]:
    """(proto, local, remote, state) of every TCP/UDP socket the process holds, from /proc/net."""
    inodes = _socket_inodes(pid)
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) > 9 and parts[9] in inodes:
                found.append((proto, _hex_addr(parts[1]), _hex_addr(parts[2]), parts[3]))
    return found


def listening_sockets(pids: set[int]) -> list[tuple[int, str, int]]:
    """(pid, address, port) of every listening TCP socket and every UDP socket of the processes, by inode."""
    out = []
    for pid in pids:
        for proto, local, _remote, state in inet_sockets(pid):
            if proto.startswith("udp") or state == "0A":  # TCP_LISTEN
                ip, port = local.rsplit(":", 1)
                out.append((pid, ip, int(port)))
    return out


def descendants(root: int) -> set[int]:
    """root and every process below it (from /proc's parent links)."""
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            parent[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, frontier = {root}, [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p and c not in out]
        out.update(kids)
        frontier += kids
    return out


def non_loopback(sockets: list[tuple[str, str, str, str]]) -> list[tuple[str, str, str, str]]:
    """Sockets bound to or talking to anything but loopback, and any UDP socket at all (multicast scouting)."""
    bad = []
    for proto, local, remote, state in sockets:
        lip = local.rsplit(":", 1)[0]
        rip = remote.rsplit(":", 1)[0]
        loop = is_loopback(lip)
        rloop = is_loopback(rip) or rip in ("0.0.0.0", "::")
        if proto.startswith("udp") or not loop or not rloop:
            bad.append((proto, local, remote, state))
    return bad
