"""A seccomp filter that takes from a service the system calls no service of the cell needs.

Debugging and reading other processes (ptrace, process_vm_*), mounting and namespaces, loading
kernel code (bpf, modules, kexec), the clock and the machine (reboot, swap, settimeofday),
the kernel keyring, perf events, userfaultfd, io_uring (which bypasses seccomp for what it
does), file handles (open_by_handle_at sidesteps path checks), and raw or packet sockets
(which would let a process speak TCP past Landlock's port rules). Each fails with EPERM, so a
library that probes for one sees "not permitted", not a dead process.

The filter is classic BPF over `struct seccomp_data` and is built here for x86_64 only; on
another architecture it is reported as not enforced, never guessed at.
"""

from __future__ import annotations

import ctypes
import errno
import os
import platform
import socket
import struct

_SYS_SECCOMP_X86_64 = 317
_SECCOMP_SET_MODE_FILTER = 1
_SECCOMP_FILTER_FLAG_TSYNC = 1

_AUDIT_ARCH_X86_64 = 0xC000003E
_X32_SYSCALL_BIT = 0x40000000

_RET_ALLOW = 0x7FFF0000
_RET_ERRNO = 0x00050000
_RET_KILL_PROCESS = 0x80000000

_LD_W_ABS = 0x20
_JEQ_K = 0x15
_JGE_K = 0x35
_AND_K = 0x54
_RET_K = 0x06

# struct seccomp_data: int nr; u32 arch; u64 instruction_pointer; u64 args[6].
_OFF_NR = 0
_OFF_ARCH = 4
_OFF_ARG0 = 16
_OFF_ARG1 = 24

# The denied calls by name, with their x86_64 numbers.
DENIED_X86_64: dict[str, int] = {
    "ptrace": 101,
    "syslog": 103,
    "uselib": 134,
    "pivot_root": 155,
    "chroot": 161,
    "acct": 163,
    "settimeofday": 164,
    "mount": 165,
    "umount2": 166,
    "swapon": 167,
    "swapoff": 168,
    "reboot": 169,
    "iopl": 172,
    "ioperm": 173,
    "init_module": 175,
    "delete_module": 176,
    "quotactl": 179,
    "clock_settime": 227,
    "kexec_load": 246,
    "add_key": 248,
    "request_key": 249,
    "keyctl": 250,
    "unshare": 272,
    "perf_event_open": 298,
    "name_to_handle_at": 303,
    "open_by_handle_at": 304,
    "clock_adjtime": 305,
    "setns": 308,
    "process_vm_readv": 310,
    "process_vm_writev": 311,
    "kcmp": 312,
    "finit_module": 313,
    "kexec_file_load": 320,
    "bpf": 321,
    "userfaultfd": 323,
    "io_uring_setup": 425,
    "io_uring_enter": 426,
    "io_uring_register": 427,
    "open_tree": 428,
    "move_mount": 429,
    "fsopen": 430,
    "fsconfig": 431,
    "fsmount": 432,
    "fspick": 433,
    "mount_setattr": 442,
}
_SOCKET_X86_64 = 41
_SOCK_TYPE_MASK = 0xF
_SOCK_PACKET = 10


def supported() -> bool:
    """Whether this module can build a filter for this machine."""
    return platform.machine() == "x86_64"


def _insn(code: int, k: int, jt: int = 0, jf: int = 0) -> bytes:
    return struct.pack("=HBBI", code, jt, jf, k)


def build_program() -> bytes:
    """The filter as BPF instructions, for x86_64."""
    deny = _RET_ERRNO | errno.EPERM
    numbers = sorted(DENIED_X86_64.values())
    count = len(numbers)
    program = [
        _insn(_LD_W_ABS, _OFF_ARCH),
        # Another architecture's calls (a 32-bit int 0x80 from this process): not ours, kill.
        _insn(_JEQ_K, _AUDIT_ARCH_X86_64, jt=1),
        _insn(_RET_K, _RET_KILL_PROCESS),
        _insn(_LD_W_ABS, _OFF_NR),
        # The x32 ABI's numbers alias the same calls with a high bit set: refuse them all.
        _insn(_JGE_K, _X32_SYSCALL_BIT, jf=1),
        _insn(_RET_K, deny),
    ]
    # Test i jumps, on a match, to the deny after the socket test and the allow: count + 2.
    program += [_insn(_JEQ_K, n, jt=count + 1 - i) for i, n in enumerate(numbers)]
    program += [
        _insn(_JEQ_K, _SOCKET_X86_64, jt=2),
        _insn(_RET_K, _RET_ALLOW),
        _insn(_RET_K, deny),
        # socket(2): no packet sockets, no raw or SOCK_PACKET IP sockets (netlink stays).
        _insn(_LD_W_ABS, _OFF_ARG0),
        _insn(_JEQ_K, socket.AF_PACKET, jt=8),
        _insn(_JEQ_K, socket.AF_INET, jt=2),
        _insn(_JEQ_K, socket.AF_INET6, jt=1),
        _insn(_RET_K, _RET_ALLOW),
        _insn(_LD_W_ABS, _OFF_ARG1),
        _insn(_AND_K, _SOCK_TYPE_MASK),
        _insn(_JEQ_K, socket.SOCK_RAW, jt=2),
        _insn(_JEQ_K, _SOCK_PACKET, jt=1),
        _insn(_RET_K, _RET_ALLOW),
        _insn(_RET_K, deny),
    ]
    return b"".join(program)


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]


def install() -> None:
    """Install the filter on every thread of this process; needs no_new_privs. Irreversible."""
    program = build_program()
    buffer = ctypes.create_string_buffer(program, len(program))
    fprog = _SockFprog(len(program) // 8, ctypes.cast(buffer, ctypes.c_void_p).value)
    libc = ctypes.CDLL(None, use_errno=True)
    libc.syscall.restype = ctypes.c_long
    result = libc.syscall(
        _SYS_SECCOMP_X86_64,
        _SECCOMP_SET_MODE_FILTER,
        _SECCOMP_FILTER_FLAG_TSYNC,
        ctypes.byref(fprog),
    )
    if result != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"seccomp(SET_MODE_FILTER): {os.strerror(code)}")
