"""tools/vcan_vm.py, pure helpers (tested on the host by tests/test_vcan_vm_tool.py)."""

from __future__ import annotations

import lzma
import re
import shlex
import struct
import zlib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from vcan_vm_lib.constants import (
    DEFAULT_MEM,
    ENV_KEEP,
    ENV_NAME_RE,
    ENV_PREFIXES,
    GUEST_RW,
    GZIP_MAGIC,
    HOSTROOT_TAG,
    KERNEL_META_PACKAGE,
    LOG_PREFIX,
    RW_TAG,
    XZ_MAGIC,
    VMError,
)


def host_has_vcan() -> bool:
    """True when this kernel already has a vcan0 link, so no VM is needed."""
    return Path("/sys/class/net/vcan0").exists()


def parse_kernel_package(apt_cache_depends_output: str) -> str:
    """The concrete kernel package named by `apt-cache depends linux-image-amd64`.

    Lines look like ``  Depends: linux-image-6.1.0-58-amd64`` (a leading ``|`` marks an alternative). The
    ``-unsigned``/``-dbg`` flavours are skipped in favour of the plain one.
    """
    candidates = []
    for line in apt_cache_depends_output.splitlines():
        m = re.match(r"\s*\|?\s*(?:Pre)?Depends:\s*<?(linux-image-[0-9][A-Za-z0-9.+~-]*)>?\s*$", line)
        if m:
            candidates.append(m.group(1))
    plain = [c for c in candidates if not c.endswith(("-unsigned", "-dbg"))]
    if plain:
        return plain[0]
    if candidates:
        return candidates[0]
    raise VMError(
        f"could not find a linux-image-<version> dependency in `apt-cache depends {KERNEL_META_PACKAGE}` output:\n"
        f"{apt_cache_depends_output.strip() or '(empty)'}\n"
        "expected a line like '  Depends: linux-image-6.1.0-58-amd64'; run `apt-get update` and retry"
    )


def kernel_release_from_package(package: str) -> str:
    """'linux-image-6.1.0-58-amd64' -> '6.1.0-58-amd64' (the `uname -r` of that kernel, the cache key)."""
    release = package.removeprefix("linux-image-")
    return release.removesuffix("-unsigned")


def find_magic(data: bytes, magic: bytes) -> list[int]:
    """Every offset of `magic` in `data`, in order."""
    offsets, start = [], 0
    while True:
        i = data.find(magic, start)
        if i < 0:
            return offsets
        offsets.append(i)
        start = i + 1


def decompress_bzimage(bzimage: bytes) -> bytes:
    """The plain ELF vmlinux inside a bzImage (xz or gzip payload), so TCG skips the slow in-guest decompression.

    Tries each xz (then gzip) magic in turn, because the setup code may contain the bytes by chance; accepts the
    first that decompresses to an ELF image. The payload is followed by trailing data, which is ignored.
    """
    for off in find_magic(bzimage, XZ_MAGIC):
        d = lzma.LZMADecompressor(format=lzma.FORMAT_XZ)
        try:
            out = d.decompress(bzimage[off:])
        except lzma.LZMAError:
            continue
        if d.eof and out[:4] == b"\x7fELF":
            return out
    for off in find_magic(bzimage, GZIP_MAGIC):
        d = zlib.decompressobj(16 + zlib.MAX_WBITS)
        try:
            out = d.decompress(bzimage[off:])
        except zlib.error:
            continue
        if d.eof and out[:4] == b"\x7fELF":
            return out
    raise VMError("no xz or gzip payload holding an ELF image was found in the kernel image")


def elf_has_pvh_note(elf: bytes) -> bool:
    """True when an ELF64 kernel carries XEN_ELFNOTE_PHYS32_ENTRY (name 'Xen', type 18), which qemu's -kernel
    needs to boot an uncompressed vmlinux directly (PVH entry)."""
    if len(elf) < 64 or elf[:4] != b"\x7fELF" or elf[4] != 2 or elf[5] != 1:
        return False
    (e_phoff,) = struct.unpack_from("<Q", elf, 0x20)
    e_phentsize, e_phnum = struct.unpack_from("<HH", elf, 0x36)
    for i in range(e_phnum):
        base = e_phoff + i * e_phentsize
        if base + 56 > len(elf):
            return False
        p_type, _flags, p_offset, _vaddr, _paddr, p_filesz = struct.unpack_from("<IIQQQQ", elf, base)
        if p_type != 4:  # PT_NOTE
            continue
        off, end = p_offset, min(p_offset + p_filesz, len(elf))
        while off + 12 <= end:
            namesz, descsz, ntype = struct.unpack_from("<III", elf, off)
            name = elf[off + 12 : off + 12 + namesz].rstrip(b"\0")
            if name == b"Xen" and ntype == 18:
                return True
            off += 12 + ((namesz + 3) & ~3) + ((descsz + 3) & ~3)
    return False


def _module_name(path: str) -> str:
    base = path.rsplit("/", 1)[-1]
    base = re.sub(r"\.ko(\.(xz|gz|zst))?$", "", base)
    return base.replace("-", "_")


def parse_modules_dep(text: str) -> dict[str, tuple[str, list[str]]]:
    """modules.dep -> {name: (relative path, [dependency paths])}; names use '_' for '-'."""
    table: dict[str, tuple[str, list[str]]] = {}
    for line in text.splitlines():
        if ":" not in line:
            continue
        path, _, deps = line.partition(":")
        path = path.strip()
        table[_module_name(path)] = (path, deps.split())
    return table


def elf_section(elf: bytes, wanted: str) -> bytes | None:
    """The contents of the ELF64 little-endian section named `wanted`, or None."""
    if len(elf) < 64 or elf[:4] != b"\x7fELF" or elf[4] != 2 or elf[5] != 1:
        return None
    (e_shoff,) = struct.unpack_from("<Q", elf, 0x28)
    e_shentsize, e_shnum, e_shstrndx = struct.unpack_from("<HHH", elf, 0x3A)
    if e_shoff == 0 or e_shstrndx >= e_shnum or e_shoff + e_shnum * e_shentsize > len(elf):
        return None

    def header(i: int) -> tuple[int, int, int]:
        sh_name, _type, _flags, _addr, sh_offset, sh_size = struct.unpack_from("<IIQQQQ", elf, e_shoff + i * e_shentsize)
        return sh_name, sh_offset, sh_size

    _, str_off, str_size = header(e_shstrndx)
    strtab = elf[str_off : str_off + str_size]
    for i in range(e_shnum):
        sh_name, off, size = header(i)
        end = strtab.find(b"\0", sh_name)
        if strtab[sh_name:end].decode(errors="replace") == wanted:
            return elf[off : off + size]
    return None


def modinfo_depends(ko: bytes) -> list[str]:
    """The `depends=` names in a kernel module's .modinfo section (what depmod turns into modules.dep)."""
    info = elf_section(ko, ".modinfo")
    if info is None:
        raise VMError("not an ELF64 kernel module with a .modinfo section")
    for field in info.split(b"\0"):
        if field.startswith(b"depends="):
            return [d.replace("-", "_") for d in field[8:].decode().split(",") if d]
    return []


def synthesize_modules_dep(moddir: Path, wanted: Iterable[str]) -> str:
    """modules.dep text for `wanted` and their dependency closure, read from each module's .modinfo.

    Debian's kernel packages do not ship modules.dep (depmod writes it at install time, and a kernel is never
    installed on the host here), so it is rebuilt from the modules themselves.
    """
    index: dict[str, str] = {}
    for ko in sorted(moddir.joinpath("kernel").rglob("*.ko*")):
        index.setdefault(_module_name(ko.name), ko.relative_to(moddir).as_posix())
    lines, todo, done = [], [w.replace("-", "_") for w in wanted], set()
    for _ in range(10_000):  # bounded: far more modules than any closure here
        if not todo:
            break
        name = todo.pop()
        if name in done or name not in index:
            continue
        done.add(name)
        rel = index[name]
        data = (moddir / rel).read_bytes()
        if rel.endswith(".xz"):
            data = lzma.decompress(data)
        elif rel.endswith(".gz"):
            data = zlib.decompress(data, 16 + zlib.MAX_WBITS)
        deps = modinfo_depends(data)
        missing = [d for d in deps if d not in index]
        if missing:
            raise VMError(f"{rel} depends on {', '.join(missing)}, which this kernel tree does not have")
        lines.append(f"{rel}: " + " ".join(index[d] for d in deps))
        todo.extend(deps)
    return "\n".join(sorted(lines)) + "\n"


def parse_modules_builtin(text: str) -> set[str]:
    """modules.builtin (one path per line) -> set of built-in module names."""
    return {_module_name(line.strip()) for line in text.splitlines() if line.strip()}


def module_load_order(
    wanted: Iterable[str], modules_dep: str, modules_builtin: str = "", optional: Iterable[str] = ()
) -> list[str]:
    """Relative .ko paths to insmod, dependencies first, each once (depth-first post-order over modules.dep).

    A wanted module that is built in is skipped; one missing from both files is an error unless optional.
    """
    table = parse_modules_dep(modules_dep)
    by_path = {path: name for name, (path, _) in table.items()}
    builtin = parse_modules_builtin(modules_builtin)
    optional = {o.replace("-", "_") for o in optional}
    order: list[str] = []
    seen: set[str] = set()

    def visit(name: str, chain: tuple[str, ...]) -> None:
        if name in seen:
            return
        if name in chain:
            raise VMError(f"dependency cycle in modules.dep: {' -> '.join(chain + (name,))}")
        path, deps = table[name]
        for dep_path in deps:
            dep = by_path.get(dep_path, _module_name(dep_path))
            if dep not in table:
                raise VMError(f"modules.dep: {path} needs {dep_path}, which has no entry of its own")
            visit(dep, chain + (name,))
        seen.add(name)
        order.append(path)

    for raw in wanted:
        name = raw.replace("-", "_")
        if name in table:
            visit(name, ())
        elif name in builtin or name in optional:
            continue
        else:
            raise VMError(f"kernel module {raw!r} is neither in modules.dep nor in modules.builtin")
    return order


class CpioWriter:
    """A minimal newc ("070701") cpio archive writer: what the kernel unpacks as an initramfs."""

    def __init__(self) -> None:
        self._chunks: list[bytes] = []
        self._ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"", rdev: tuple[int, int] = (0, 0), nlink: int = 1):
        name_b = name.encode() + b"\0"
        fields = (self._ino, mode, 0, 0, nlink, 0, len(data), 0, 0, rdev[0], rdev[1], len(name_b), 0)
        header = b"070701" + b"".join(b"%08X" % f for f in fields)
        self._ino += 1
        self._chunks.append(header + name_b)
        self._chunks.append(b"\0" * (-(len(header) + len(name_b)) % 4))
        self._chunks.append(data)
        self._chunks.append(b"\0" * (-len(data) % 4))

    def add_dir(self, name: str, perm: int = 0o755) -> None:
        self._entry(name, 0o040000 | perm, nlink=2)

    def add_file(self, name: str, data: bytes, perm: int = 0o644) -> None:
        self._entry(name, 0o100000 | perm, data)

    def add_symlink(self, name: str, target: str) -> None:
        self._entry(name, 0o120777, target.encode())

    def add_chardev(self, name: str, major: int, minor: int, perm: int = 0o600) -> None:
        self._entry(name, 0o020000 | perm, rdev=(major, minor))

    def getvalue(self) -> bytes:
        """The archive, trailer included, padded to 512 bytes."""
        trailer = CpioWriter()
        trailer._ino = 0
        trailer._entry("TRAILER!!!", 0, nlink=1)
        out = b"".join(self._chunks) + b"".join(trailer._chunks)
        return out + b"\0" * (-len(out) % 512)


def read_cpio_newc(archive: bytes) -> list[tuple[str, int, bytes]]:
    """(name, mode, data) for each entry of a newc archive, trailer excluded. Used to check the writer."""
    entries, off = [], 0
    while True:
        if archive[off : off + 6] != b"070701":
            raise ValueError(f"bad cpio magic at offset {off}")
        fields = [int(archive[off + 6 + 8 * i : off + 14 + 8 * i], 16) for i in range(13)]
        mode, filesize, namesize = fields[1], fields[6], fields[11]
        name_start = off + 110
        name = archive[name_start : name_start + namesize - 1].decode()
        data_start = name_start + namesize + (-(110 + namesize) % 4)
        data = archive[data_start : data_start + filesize]
        off = data_start + filesize + (-filesize % 4)
        if name == "TRAILER!!!":
            return entries
        entries.append((name, mode, data))


def filter_env(environ: Mapping[str, str], extra: Iterable[str] = ()) -> dict[str, str]:
    """The variables that matter inside the guest: ENV_KEEP, names with ENV_PREFIXES, and `extra` names."""
    keep = set(ENV_KEEP) | set(extra)
    return {
        k: v
        for k, v in sorted(environ.items())
        if ENV_NAME_RE.match(k) and "\0" not in v and (k in keep or k.startswith(ENV_PREFIXES))
    }


def render_run_script(cmd: Sequence[str], cwd: str, env: Mapping[str, str], rw_dir: str = GUEST_RW) -> str:
    """The POSIX sh script the guest runs (chrooted into the host's /): env, cd, the command, its exit code.

    stdout/stderr go to files in `rw_dir` (streamed by the host while the command runs); `rc` is written last,
    through a rename, so the host never reads half of it.
    """
    if not cmd:
        raise ValueError("empty command")
    q = shlex.quote
    lines = ["# generated by tools/vcan_vm.py; runs inside the guest", "set -u"]
    lines.append(f"R={q(rw_dir)}")
    lines += [f"export {k}={q(v)}" for k, v in env.items()]
    lines.append("export ABS_HIL_IN_VCAN_VM=1")
    lines.append(': > "$R/started"')
    lines.append('exec </dev/null >"$R/stdout" 2>"$R/stderr"')
    lines.append(f'cd {q(cwd)} || {{ echo "{LOG_PREFIX} cannot cd to {cwd} in the guest" >&2; echo 125 > "$R/rc.tmp"; '
                 'mv "$R/rc.tmp" "$R/rc"; exit 0; }')
    lines.append(" ".join(q(c) for c in cmd))
    lines.append('echo $? > "$R/rc.tmp"')
    lines.append('mv "$R/rc.tmp" "$R/rc"')
    return "\n".join(lines) + "\n"


# The guest's PID 1, run by static busybox from the initramfs.
INIT_SCRIPT = r"""#!/bin/busybox sh
/bin/busybox --install -s
export PATH=/bin:/sbin:/usr/bin:/usr/sbin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev 2>/dev/null
say() { echo "vcan-vm-guest: $*" > /dev/console; }
RW=/mnt/rw
die() {
    say "FATAL: $*"
    echo "$*" >> "$RW/guest_error" 2>/dev/null
    sync; poweroff -f; sleep 5; exit 1
}
while read -r m; do
    [ -n "$m" ] && { insmod "/lib/modules/$m" || say "insmod $m failed"; }
done < /lib/modules/load-order
mkdir -p /mnt/rw /mnt/lower /mnt/ovl /newroot
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 @RW_TAG@ /mnt/rw || die "cannot mount the rw 9p share"
VCAN_COUNT=1
[ -f /mnt/rw/guest.conf ] && . /mnt/rw/guest.conf
mount -t 9p -o ro,trans=virtio,version=9p2000.L,cache=loose,msize=512000 @HOSTROOT_TAG@ /mnt/lower \
    || die "cannot mount the host's / over 9p"
mount -t tmpfs -o mode=755,size=80% tmpfs /mnt/ovl || die "tmpfs for the overlay"
mkdir -p /mnt/ovl/upper /mnt/ovl/work
mount -t overlay -o lowerdir=/mnt/lower,upperdir=/mnt/ovl/upper,workdir=/mnt/ovl/work overlay /newroot \
    || die "cannot mount the overlay over the host's /"
mkdir -p /newroot/proc /newroot/sys /newroot/dev /newroot/run
mount -t proc proc /newroot/proc
mount -t sysfs sysfs /newroot/sys
mount -t devtmpfs devtmpfs /newroot/dev || die "devtmpfs"
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts -o newinstance,ptmxmode=0666,mode=620 devpts /newroot/dev/pts
mount -t tmpfs -o mode=1777 tmpfs /newroot/dev/shm
mount -t tmpfs -o mode=755 tmpfs /newroot/run
mkdir -p /newroot@GUEST_RW@
mount -o move /mnt/rw /newroot@GUEST_RW@ || die "cannot move the rw share into the new root"
RW=/newroot@GUEST_RW@
ip link set lo up || die "ip link set lo up"
i=0
while [ "$i" -lt "$VCAN_COUNT" ]; do
    ip link add dev "vcan$i" type vcan || die "ip link add dev vcan$i type vcan"
    ip link set "vcan$i" mtu 72 || die "ip link set vcan$i mtu 72 (CAN FD)"
    ip link set "vcan$i" up || die "ip link set vcan$i up"
    i=$((i + 1))
done
chroot /newroot /bin/sh @GUEST_RW@/run.sh
say "command finished"
sync
poweroff -f
sleep 10
"""


def render_init_script() -> str:
    return (
        INIT_SCRIPT.replace("@RW_TAG@", RW_TAG).replace("@HOSTROOT_TAG@", HOSTROOT_TAG).replace("@GUEST_RW@", GUEST_RW)
    )


def build_initramfs(busybox: bytes, modules: Sequence[tuple[str, bytes]], init_script: str) -> bytes:
    """newc cpio: /init, /bin/busybox, /dev/console, and the modules flat in /lib/modules with `load-order`."""
    w = CpioWriter()
    for d in ("bin", "sbin", "usr", "usr/bin", "usr/sbin", "dev", "proc", "sys", "mnt", "lib", "lib/modules", "tmp"):
        w.add_dir(d)
    w.add_chardev("dev/console", 5, 1)  # the kernel opens it for init's stdio before devtmpfs is mounted
    w.add_file("bin/busybox", busybox, 0o755)
    w.add_symlink("bin/sh", "busybox")
    names = []
    for name, data in modules:
        w.add_file(f"lib/modules/{name}", data)
        names.append(name)
    w.add_file("lib/modules/load-order", ("\n".join(names) + "\n").encode())
    w.add_file("init", init_script.encode(), 0o755)
    return w.getvalue()


def qemu_command(
    qemu: str, kernel: Path, initrd: Path, rw_dir: Path, console_log: Path, mem: str = DEFAULT_MEM
) -> list[str]:
    """The qemu command line: TCG (KVM here is a PVM backend that cannot boot a normal guest), 1 vCPU, no NIC.

    ``mitigations=off``: the guest's Spectre mitigations (retpolines, usercopy barriers) defeat TCG's block
    chaining on every kernel entry; without them Python imports over 9p take about half as long (measured here:
    `import numpy, can, cantools` 5.7-6.1 s vs 12.6-16.7 s). The guest is a throwaway with one user and no
    network: there is nothing for them to protect.
    """
    append = "console=ttyS0 quiet loglevel=3 panic=-1 mitigations=off"
    return [
        qemu, "-accel", "tcg", "-cpu", "max", "-M", "pc", "-m", mem, "-smp", "1",
        "-nodefaults", "-no-user-config", "-no-reboot", "-nic", "none", "-display", "none", "-monitor", "none",
        "-serial", f"file:{console_log}",
        "-kernel", str(kernel), "-initrd", str(initrd), "-append", append,
        "-fsdev", "local,id=hostroot,path=/,readonly=on,security_model=none,multidevs=remap",
        "-device", f"virtio-9p-pci,fsdev=hostroot,mount_tag={HOSTROOT_TAG}",
        "-fsdev", f"local,id=absrw,path={rw_dir},security_model=none",
        "-device", f"virtio-9p-pci,fsdev=absrw,mount_tag={RW_TAG}",
    ]  # fmt: skip
