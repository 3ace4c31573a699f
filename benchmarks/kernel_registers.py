"""Registers per thread of the step's CUDA kernels, without a GPU.

    python -m benchmarks.kernel_registers [--arch 90] [--max-registers N] [--laws hertz,sjkr,elb]

Warp compiles each kernel's module ahead of time with NVRTC (which needs no driver) to a cubin for
``sm_<arch>``; the register count is read from the cubin's ``.nv.info`` attributes (EIATTR_REGCOUNT), so
neither a GPU nor cuobjdump is needed. Register pressure caps the resident warps (65,536 registers per
multiprocessor on sm_90: 104 registers per thread leave 25% occupancy at block 256), which Nsight Compute
showed to bound the force kernels at 1M particles (benchmarks/RESULTS.md, session 5).
"""

import argparse
import pathlib
import struct
import sys
import tempfile

import warp as wp

# Also run as a script (python benchmarks/kernel_registers.py): the repository's root on the path.
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1]))

EIATTR_REGCOUNT = 0x2F
EIFMT_SVAL = 0x04


def cubin_registers(path) -> dict:
    """{kernel symbol: registers per thread} from a CUDA ELF (cubin) file."""
    data = open(path, "rb").read()
    if data[:4] != b"\x7fELF" or data[4] != 2:
        raise ValueError(f"{path}: not a 64-bit ELF file (a cubin)")
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + k * shentsize) for k in range(shnum)]

    def c_string(offset):
        return data[offset:data.index(b"\0", offset)].decode()

    names = sections[shstrndx][4]
    symbols = {}
    for sec in sections:
        if sec[1] == 2:  # SHT_SYMTAB: 24-byte entries, names in the linked string table
            strings = sections[sec[6]][4]
            for k in range(sec[5] // 24):
                symbols[k] = c_string(strings + struct.unpack_from("<I", data, sec[4] + 24 * k)[0])
    registers = {}
    for sec in sections:
        if not c_string(names + sec[0]).startswith(".nv.info"):
            continue
        offset, end = sec[4], sec[4] + sec[5]
        while offset + 4 <= end:
            fmt, attr, size = struct.unpack_from("<BBH", data, offset)
            if fmt == EIFMT_SVAL:
                if attr == EIATTR_REGCOUNT:
                    function, count = struct.unpack_from("<II", data, offset + 4)
                    registers[symbols.get(function, function)] = count
                offset += 4 + size
            else:  # EIFMT_NVAL / BVAL / HVAL: the value sits in the 2-byte size field
                offset += 4
    return registers


def kernel_registers(kernel, arch=90) -> int:
    """Registers per thread of one Warp kernel compiled for ``sm_<arch>``."""
    path = wp.compile_aot_module(kernel.module, arch=arch, module_dir=tempfile.mkdtemp(), use_ptx=False)[0]
    found = [count for name, count in cubin_registers(str(path)).items() if kernel.key in str(name)]
    if len(found) != 1:
        raise RuntimeError(f"{kernel.key}: {len(found)} register counts in {path}")
    return found[0]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", type=int, default=90, help="CUDA compute capability x 10 (default 90: H100/H200)")
    p.add_argument("--max-registers", type=int, default=None, help="Simulator force_max_registers to apply")
    p.add_argument("--laws", default="hertz,sjkr,elb")
    p.add_argument("--wall-kinds", default="plane,mesh,rect",
                   help="the wall kinds compiled in (the drawdown scenes: rect; the box benchmark: plane)")
    args = p.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    from benchmarks.bench_engine import LAWS
    from warp_dem.kernels.detection import make_detection_kernels
    from warp_dem.kernels.forces import make_force_kernels
    from warp_dem.kernels.integrate import make_integrators
    from warp_dem.model import WALL_MESH, WALL_PLANE, WALL_RECT

    names = {"plane": WALL_PLANE, "mesh": WALL_MESH, "rect": WALL_RECT}
    kinds = tuple(sorted(names[k] for k in args.wall_kinds.split(",") if k))

    kick_drift, kick = make_integrators(wp.float32)
    print(f"{'law':6s} {'kernel':14s} registers (sm_{args.arch}, float32, force_max_registers={args.max_registers}, "
          f"walls {args.wall_kinds})")
    for law_name in args.laws.split(","):
        key = LAWS[law_name]().kernel_key()
        forces = make_force_kernels(wp.float32, key, args.max_registers, kinds)
        search = make_detection_kernels(wp.float32, key, kinds)[0]
        kernels = [(name, forces[name]) for name in ("walls", "particle", "contact", "sum")]
        for name, kernel in (*kernels, ("search", search), ("kick_drift", kick_drift), ("kick", kick)):
            print(f"{law_name:6s} {name:14s} {kernel_registers(kernel, args.arch):4d}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
