"""Where pybullet's and numpy's C functions are in this process, for the compiled loop to call them.

The C functions the loop calls (worker/c_calls.C_FUNCTIONS) are exported by pybullet's
extension module, but the table that maps a physicsClientId to its client handle
(`sPhysicsClients1` in pybullet.c) is a static variable: it is found through the ELF symbol table
(.symtab) of the extension file, read here without nm or any ELF library, and addressed from the
load base of an exported function. numpy's BLAS functions (worker/c_calls.BLAS_FUNCTIONS) are
found in the scipy-openblas library it loaded. Nothing here is trusted yet: worker/native_binding.py
checks these addresses against pybullet's and numpy's Python functions before any World uses them.
Every lookup answers None where it fails (another build or platform, a stripped file, the
DEMEWALK_NO_NATIVE_LOOP=1 environment variable).
"""

from __future__ import annotations

import ctypes
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pybullet as pb

from demewalk.worker.c_calls import BLAS_FUNCTIONS, C_FUNCTIONS

#: Setting this environment variable to 1 keeps every World on the Python path.
DISABLE_ENV = "DEMEWALK_NO_NATIVE_LOOP"

_TABLE_SYMBOL = "sPhysicsClients1"  # b3PhysicsClientHandle sPhysicsClients1[MAX_PHYSICS_CLIENTS]
_ANCHOR_SYMBOL = "b3GetStatusType"  # any exported function: its address gives the load base


def elf_symbols(path: str | Path, names: set[str]) -> dict[str, tuple[int, int]]:
    """(st_value, st_size) of the named symbols in the .symtab of a 64-bit little-endian ELF file.

    Returns only the names found; an empty dict if the file is not such an ELF or has no .symtab.
    """
    with open(path, "rb") as f:
        head = f.read(64)
        if len(head) < 64 or head[:4] != b"\x7fELF" or head[4] != 2 or head[5] != 1:
            return {}
        shoff, = struct.unpack_from("<Q", head, 0x28)
        shentsize, shnum = struct.unpack_from("<HH", head, 0x3A)
        if shentsize != 64 or shnum == 0:
            return {}
        f.seek(shoff)
        table = f.read(shentsize * shnum)
        sections = [struct.unpack_from("<IIQQQQIIQQ", table, i * shentsize) for i in range(shnum)]
        symtabs = [s for s in sections if s[1] == 2]  # SHT_SYMTAB
        if not symtabs:
            return {}
        _, _, _, _, sym_off, sym_size, strtab_index, _, _, sym_entsize = symtabs[0]
        if sym_entsize != 24 or not 0 <= strtab_index < shnum:
            return {}
        str_off, str_size = sections[strtab_index][4], sections[strtab_index][5]
        f.seek(str_off)
        strtab = f.read(str_size)
        f.seek(sym_off)
        symbols = f.read(sym_size)
    wanted = {n.encode(): n for n in names}
    found: dict[str, tuple[int, int]] = {}
    for off in range(0, len(symbols) - 23, 24):
        st_name, _info, _other, _shndx, st_value, st_size = struct.unpack_from("<IBBHQQ", symbols, off)
        end = strtab.find(b"\0", st_name)
        name = wanted.get(strtab[st_name:end])
        if name is not None and st_value:
            found[name] = (st_value, st_size)
    return found


@dataclass(frozen=True, slots=True)
class CApi:
    """Run-time addresses of pybullet's client table and of the C functions the loop calls."""

    table_addr: int  # address of sPhysicsClients1[0]
    table_len: int  # MAX_PHYSICS_CLIENTS
    functions: npt.NDArray[np.int64]  # indexed by the F_* constants


def find_c_api(so_path: str | None = None) -> CApi | None:
    """Locate the client table and the C functions in the loaded pybullet extension, or None."""
    if os.environ.get(DISABLE_ENV, "") == "1":
        return None
    so_path = so_path or pb.__file__
    if not so_path or not os.path.isfile(so_path):
        return None
    syms = elf_symbols(so_path, {_TABLE_SYMBOL, _ANCHOR_SYMBOL})
    if _TABLE_SYMBOL not in syms or _ANCHOR_SYMBOL not in syms:
        return None
    table_value, table_size = syms[_TABLE_SYMBOL]
    if table_size == 0 or table_size % 8:
        return None
    try:
        # RTLD_NOLOAD: the module pybullet already loaded, never a second copy of it.
        lib = ctypes.CDLL(so_path, mode=os.RTLD_NOLOAD | os.RTLD_NOW)
        addrs = [ctypes.cast(getattr(lib, n), ctypes.c_void_p).value for n in C_FUNCTIONS]
        anchor = ctypes.cast(getattr(lib, _ANCHOR_SYMBOL), ctypes.c_void_p).value
        libc = ctypes.CDLL(None)
        clock = ctypes.cast(libc.clock_gettime, ctypes.c_void_p).value
    except (OSError, AttributeError):
        return None
    if anchor is None or clock is None or any(a is None for a in addrs):
        return None
    base = anchor - syms[_ANCHOR_SYMBOL][0]
    functions = np.array([*addrs, clock], dtype=np.int64)
    return CApi(base + table_value, table_size // 8, functions)


def client_handle(api: CApi, client_id: int) -> int:
    """The b3PhysicsClientHandle of a physicsClientId (0 if none), read from pybullet's table."""
    if not 0 <= client_id < api.table_len:
        return 0
    return ctypes.c_int64.from_address(api.table_addr + 8 * client_id).value


def _loaded_openblas() -> str | None:
    """The path of the OpenBLAS numpy loaded (its scipy-openblas build with 64-bit ints), if any."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return None
    for line in maps.splitlines():
        path = line.split(maxsplit=5)[-1] if line.count(" ") >= 5 else ""
        if "scipy_openblas64_" in Path(path).name and path.endswith(".so"):
            return path
    return None


def find_openblas() -> npt.NDArray[np.int64] | None:
    """Addresses of numpy's OpenBLAS functions in BLAS_FUNCTIONS order (the B_* indices of
    worker/native_loop.py), or None where numpy loaded another BLAS."""
    path = _loaded_openblas() if os.environ.get(DISABLE_ENV, "") != "1" else None
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_NOW)
        addrs = [ctypes.cast(getattr(lib, n), ctypes.c_void_p).value for n in BLAS_FUNCTIONS]
    except (OSError, AttributeError):
        return None
    if not addrs or any(a is None for a in addrs):
        return None
    return np.array(addrs, dtype=np.int64)
