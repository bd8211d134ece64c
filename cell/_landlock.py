"""Landlock, the Linux kernel's unprivileged sandbox, through its three system calls.

A process builds a ruleset (which kinds of access it wants the kernel to police), adds rules
(these paths, these TCP ports are allowed), and restricts itself: from then on it, and every
thread and child it makes, can reach only what the rules allow, whatever its user may do, root
included. It can never be undone. What the running kernel can police depends on its ABI
version: the file system from 1, TCP bind and connect by port from 4, ioctl on devices from 5,
signals and abstract unix sockets scoped to the process's own domain from 6.

The calls go through ctypes (`syscall(2)`); the numbers are the same on every architecture.
See the kernel's Documentation/userspace-api/landlock.rst for the model.
"""

from __future__ import annotations

import ctypes
import errno
import os
import stat
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

_SYS_CREATE_RULESET = 444
_SYS_ADD_RULE = 445
_SYS_RESTRICT_SELF = 446
_CREATE_RULESET_VERSION = 1 << 0

_RULE_PATH_BENEATH = 1
_RULE_NET_PORT = 2

# File system access rights, and the ABI that introduced each.
FS_EXECUTE = 1 << 0
FS_WRITE_FILE = 1 << 1
FS_READ_FILE = 1 << 2
FS_READ_DIR = 1 << 3
FS_REMOVE_DIR = 1 << 4
FS_REMOVE_FILE = 1 << 5
FS_MAKE_CHAR = 1 << 6
FS_MAKE_DIR = 1 << 7
FS_MAKE_REG = 1 << 8
FS_MAKE_SOCK = 1 << 9
FS_MAKE_FIFO = 1 << 10
FS_MAKE_BLOCK = 1 << 11
FS_MAKE_SYM = 1 << 12
FS_REFER = 1 << 13  # ABI 2
FS_TRUNCATE = 1 << 14  # ABI 3
FS_IOCTL_DEV = 1 << 15  # ABI 5

NET_BIND_TCP = 1 << 0  # ABI 4
NET_CONNECT_TCP = 1 << 1  # ABI 4

SCOPE_ABSTRACT_UNIX_SOCKET = 1 << 0  # ABI 6
SCOPE_SIGNAL = 1 << 1  # ABI 6

# What a rule on a file (not a folder) may carry.
_FILE_RIGHTS = FS_EXECUTE | FS_WRITE_FILE | FS_READ_FILE | FS_TRUNCATE | FS_IOCTL_DEV

READ = FS_EXECUTE | FS_READ_FILE | FS_READ_DIR
# Everything inside a folder of one's own, but device nodes.
WRITE = (
    READ
    | FS_WRITE_FILE
    | FS_REMOVE_DIR
    | FS_REMOVE_FILE
    | FS_MAKE_DIR
    | FS_MAKE_REG
    | FS_MAKE_SOCK
    | FS_MAKE_FIFO
    | FS_MAKE_SYM
    | FS_REFER
    | FS_TRUNCATE
)
# A character device such as /dev/null: read, write, and ask whether it is a terminal.
DEVICE = FS_READ_FILE | FS_WRITE_FILE | FS_IOCTL_DEV


class LandlockError(OSError):
    """The kernel refused a Landlock call; the message says which and why."""


_libc = ctypes.CDLL(None, use_errno=True)
_libc.syscall.restype = ctypes.c_long


class _RulesetAttr(ctypes.Structure):
    _fields_ = [
        ("handled_access_fs", ctypes.c_uint64),
        ("handled_access_net", ctypes.c_uint64),
        ("scoped", ctypes.c_uint64),
    ]


class _PathBeneathAttr(ctypes.Structure):
    _pack_ = 1
    _fields_ = [("allowed_access", ctypes.c_uint64), ("parent_fd", ctypes.c_int32)]


class _NetPortAttr(ctypes.Structure):
    _fields_ = [("allowed_access", ctypes.c_uint64), ("port", ctypes.c_uint64)]


def abi_version() -> int:
    """The Landlock ABI this kernel offers; 0 when it has none (or it is disabled at boot)."""
    result = _libc.syscall(_SYS_CREATE_RULESET, None, ctypes.c_size_t(0), _CREATE_RULESET_VERSION)
    return int(result) if result > 0 else 0


def handled_fs(abi: int) -> int:
    """Every file system right the kernel of this ABI polices."""
    rights = (1 << 13) - 1
    if abi >= 2:
        rights |= FS_REFER
    if abi >= 3:
        rights |= FS_TRUNCATE
    if abi >= 5:
        rights |= FS_IOCTL_DEV
    return rights


def handled_net(abi: int) -> int:
    """The TCP rights the kernel of this ABI polices (none before ABI 4)."""
    return NET_BIND_TCP | NET_CONNECT_TCP if abi >= 4 else 0


def scopes(abi: int) -> int:
    """The scopes the kernel of this ABI offers (none before ABI 6)."""
    return SCOPE_ABSTRACT_UNIX_SOCKET | SCOPE_SIGNAL if abi >= 6 else 0


@dataclass(frozen=True, slots=True)
class PathRule:
    """Access `rights` to `path` and everything beneath it."""

    path: Path
    rights: int


@dataclass
class Ruleset:
    """What one process will be allowed once it restricts itself; built, then applied once."""

    abi: int
    paths: list[PathRule] = field(default_factory=list)
    bind_ports: set[int] = field(default_factory=set)
    connect_ports: set[int] = field(default_factory=set)
    # Paths given but absent on this machine (e.g. /lib64 on some systems); nothing is granted.
    missing: list[Path] = field(default_factory=list)

    def allow(self, paths: Iterable[Path], rights: int) -> None:
        """Allow `rights` beneath each of `paths`."""
        self.paths.extend(PathRule(Path(p), rights) for p in paths)

    def apply(self) -> None:
        """Restrict this thread (and what it starts later) to the rules. Needs no_new_privs."""
        restrict(self.build())

    def build(self) -> int:
        """The ruleset as a descriptor, its paths opened now (by whoever we are now); `restrict`
        applies it later, after this process has changed user, say."""
        fs = handled_fs(self.abi)
        net = handled_net(self.abi)
        attr = _RulesetAttr(fs, net, scopes(self.abi))
        size = 24 if self.abi >= 6 else 16 if self.abi >= 4 else 8
        ruleset_fd = _libc.syscall(
            _SYS_CREATE_RULESET, ctypes.byref(attr), ctypes.c_size_t(size), 0
        )
        if ruleset_fd < 0:
            _raise("landlock_create_ruleset")
        try:
            for rule in self.paths:
                self._add_path(int(ruleset_fd), rule, fs)
            if net:
                for port, right in [(p, NET_BIND_TCP) for p in sorted(self.bind_ports)] + [
                    (p, NET_CONNECT_TCP) for p in sorted(self.connect_ports)
                ]:
                    port_attr = _NetPortAttr(right, port)
                    if _libc.syscall(
                        _SYS_ADD_RULE, int(ruleset_fd), _RULE_NET_PORT, ctypes.byref(port_attr), 0
                    ):
                        _raise(f"landlock_add_rule (TCP port {port})")
        except BaseException:
            os.close(int(ruleset_fd))
            raise
        return int(ruleset_fd)

    def _add_path(self, ruleset_fd: int, rule: PathRule, handled: int) -> None:
        try:
            fd = os.open(rule.path, os.O_PATH | os.O_CLOEXEC)
        except (FileNotFoundError, PermissionError):
            # Absent here, or out of this user's reach anyway (a folder above it is closed).
            self.missing.append(rule.path)
            return
        try:
            rights = rule.rights & handled
            if not stat.S_ISDIR(os.fstat(fd).st_mode):
                rights &= _FILE_RIGHTS
            beneath = ctypes.byref(_PathBeneathAttr(rights, fd))
            if _libc.syscall(_SYS_ADD_RULE, ruleset_fd, _RULE_PATH_BENEATH, beneath, 0):
                _raise(f"landlock_add_rule ({rule.path})")
        finally:
            os.close(fd)


def restrict(ruleset_fd: int) -> None:
    """Restrict this thread to a built ruleset (and close it). Needs no_new_privs."""
    try:
        if _libc.syscall(_SYS_RESTRICT_SELF, ruleset_fd, 0):
            _raise("landlock_restrict_self")
    finally:
        os.close(ruleset_fd)


def _raise(call: str) -> None:
    code = ctypes.get_errno()
    raise LandlockError(code, f"{call}: {os.strerror(code) or errno.errorcode.get(code, code)}")
