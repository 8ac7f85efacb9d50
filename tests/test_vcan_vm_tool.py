"""Host-side tests of tools/vcan_vm.py: the pure parts (apt output parsing, bzImage payload search, ELF notes and
sections, module ordering, the cpio writer, environment filtering, the guest scripts), the no-VM path, and one
short real boot (skipped where qemu cannot be had, or where this kernel already has vcan0)."""

from __future__ import annotations

import gzip
import importlib.util
import lzma
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "vcan_vm.py"


def _load_tool():
    spec = importlib.util.spec_from_file_location("vcan_vm", TOOL)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["vcan_vm"] = mod  # dataclasses resolve their module through sys.modules
    spec.loader.exec_module(mod)
    return mod


vm = _load_tool()


# ---------------------------------------------------------------------------------------------- apt-cache parsing


def test_kernel_package_is_read_from_apt_cache_depends() -> None:
    out = "linux-image-amd64\n  Depends: linux-image-6.1.0-58-amd64\n"
    assert vm.parse_kernel_package(out) == "linux-image-6.1.0-58-amd64"
    assert vm.kernel_release_from_package("linux-image-6.1.0-58-amd64") == "6.1.0-58-amd64"


def test_kernel_package_prefers_the_plain_flavour_and_reads_alternatives() -> None:
    out = (
        "linux-image-amd64\n"
        " |Depends: linux-image-6.12.9-amd64-unsigned\n"
        "  Depends: linux-image-6.12.9-amd64\n"
        "  Recommends: firmware-linux-free\n"
    )
    assert vm.parse_kernel_package(out) == "linux-image-6.12.9-amd64"
    assert vm.parse_kernel_package("x\n  Depends: linux-image-6.1.0-1-amd64-unsigned\n").endswith("-unsigned")
    assert vm.kernel_release_from_package("linux-image-6.1.0-1-amd64-unsigned") == "6.1.0-1-amd64"


def test_kernel_package_missing_is_an_actionable_error() -> None:
    with pytest.raises(vm.VMError, match="apt-get update"):
        vm.parse_kernel_package("linux-image-amd64\n  Depends: firmware-x\n")
    with pytest.raises(vm.VMError, match="empty"):
        vm.parse_kernel_package("")


# ------------------------------------------------------------------------------------------- bzImage -> vmlinux

FAKE_ELF = b"\x7fELF\x02\x01\x01" + bytes(range(256)) * 64


def test_find_magic_lists_every_offset() -> None:
    assert vm.find_magic(b"abXXabXab", b"ab") == [0, 4, 7]
    assert vm.find_magic(b"aaaa", b"aa") == [0, 1, 2]
    assert vm.find_magic(b"", b"ab") == []


def test_xz_payload_is_found_past_a_false_magic_and_trailing_data_ignored() -> None:
    setup_code = os.urandom(3000) + vm.XZ_MAGIC + b"not a stream" + os.urandom(500)
    payload = lzma.compress(FAKE_ELF, format=lzma.FORMAT_XZ, check=lzma.CHECK_CRC32)
    trailer = struct.pack("<I", len(FAKE_ELF)) + os.urandom(4096)
    assert vm.decompress_bzimage(setup_code + payload + trailer) == FAKE_ELF


def test_an_xz_stream_that_is_not_elf_is_skipped() -> None:
    decoy = lzma.compress(b"just some data", format=lzma.FORMAT_XZ)
    real = lzma.compress(FAKE_ELF, format=lzma.FORMAT_XZ)
    assert vm.decompress_bzimage(b"\0" * 100 + decoy + b"\0" * 64 + real + b"\0" * 8) == FAKE_ELF


def test_gzip_payload_is_the_fallback() -> None:
    assert vm.decompress_bzimage(os.urandom(2000).replace(b"\x1f\x8b", b"") + gzip.compress(FAKE_ELF) + b"t" * 9) == (
        FAKE_ELF
    )


def test_no_payload_is_an_error() -> None:
    with pytest.raises(vm.VMError, match="no xz or gzip payload"):
        vm.decompress_bzimage(b"MZ" + b"\0" * 5000)


# ------------------------------------------------------------------------------------------------ tiny ELF files


def _elf_with_note(name: bytes, ntype: int) -> bytes:
    namez = name + b"\0"
    note = struct.pack("<III", len(namez), 4, ntype) + namez + b"\0" * (-len(namez) % 4) + b"\x00\x10\x00\x01"
    header = bytearray(64)
    header[:6] = b"\x7fELF\x02\x01"
    struct.pack_into("<Q", header, 0x20, 64)  # e_phoff
    struct.pack_into("<HH", header, 0x36, 56, 1)  # e_phentsize, e_phnum
    phdr = struct.pack("<IIQQQQQQ", 4, 4, 64 + 56, 0, 0, len(note), len(note), 4)  # PT_NOTE
    return bytes(header) + phdr + note


def _elf_with_sections(sections: dict[str, bytes]) -> bytes:
    """ELF64 LE with a null section, the given ones, and .shstrtab; section headers at the end."""
    names = [""] + list(sections) + [".shstrtab"]
    shstrtab = b"".join(n.encode() + b"\0" for n in names)
    blobs = [b""] + list(sections.values()) + [shstrtab]
    body, offsets, off = b"", [], 64
    for blob in blobs:
        offsets.append(off)
        body += blob
        off += len(blob)
    name_offsets, pos = [], 0
    for n in names:
        name_offsets.append(pos)
        pos += len(n) + 1
    shoff = 64 + len(body)
    header = bytearray(64)
    header[:6] = b"\x7fELF\x02\x01"
    struct.pack_into("<Q", header, 0x28, shoff)
    struct.pack_into("<HHH", header, 0x3A, 64, len(names), len(names) - 1)
    shdrs = b"".join(
        struct.pack("<IIQQQQIIQQ", name_offsets[i], 1 if i else 0, 0, 0, offsets[i], len(blobs[i]), 0, 0, 1, 0)
        for i in range(len(names))
    )
    return bytes(header) + body + shdrs


def _ko(depends: str, name: str) -> bytes:
    modinfo = b"license=GPL\0" + f"depends={depends}\0name={name}\0".encode() + b"vermagic=6.1.0-test\0"
    return _elf_with_sections({".text": b"\x90" * 16, ".modinfo": modinfo})


def test_pvh_note_is_recognised() -> None:
    assert vm.elf_has_pvh_note(_elf_with_note(b"Xen", 18))
    assert not vm.elf_has_pvh_note(_elf_with_note(b"Xen", 17))
    assert not vm.elf_has_pvh_note(_elf_with_note(b"GNU", 18))
    assert not vm.elf_has_pvh_note(b"MZ" + b"\0" * 100)


def test_modinfo_depends_are_read_from_the_elf_section() -> None:
    assert vm.elf_section(_ko("a", "b"), ".text") == b"\x90" * 16
    assert vm.modinfo_depends(_ko("9pnet,fscache,netfs", "9p")) == ["9pnet", "fscache", "netfs"]
    assert vm.modinfo_depends(_ko("can-dev", "vcan")) == ["can_dev"]
    assert vm.modinfo_depends(_ko("", "can")) == []
    with pytest.raises(vm.VMError):
        vm.modinfo_depends(b"not elf")


def test_modules_dep_is_synthesised_from_modinfo(tmp_path: Path) -> None:
    mods = {
        "kernel/net/can/can.ko": _ko("", "can"),
        "kernel/net/can/can-raw.ko": _ko("can", "can_raw"),
        "kernel/drivers/net/can/vcan.ko": _ko("can-dev", "vcan"),
        "kernel/drivers/net/can/dev/can-dev.ko": _ko("", "can_dev"),
        "kernel/fs/unrelated.ko": _ko("", "unrelated"),
    }
    for rel, data in mods.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(data)
    (tmp_path / "kernel/net/can/can-raw.ko").unlink()
    (tmp_path / "kernel/net/can/can-raw.ko.xz").write_bytes(lzma.compress(mods["kernel/net/can/can-raw.ko"]))
    text = vm.synthesize_modules_dep(tmp_path, ["can-raw", "vcan"])
    assert "unrelated" not in text
    order = vm.module_load_order(["can_raw", "vcan"], text)
    assert order == [
        "kernel/net/can/can.ko",
        "kernel/net/can/can-raw.ko.xz",
        "kernel/drivers/net/can/dev/can-dev.ko",
        "kernel/drivers/net/can/vcan.ko",
    ]


# ------------------------------------------------------------------------------------------------- module order

MODULES_DEP = """\
kernel/drivers/virtio/virtio_ring.ko:
kernel/drivers/virtio/virtio.ko: kernel/drivers/virtio/virtio_ring.ko
kernel/drivers/virtio/virtio_pci.ko: kernel/drivers/virtio/virtio_ring.ko kernel/drivers/virtio/virtio.ko
kernel/net/9p/9pnet.ko:
kernel/net/9p/9pnet_virtio.ko: kernel/drivers/virtio/virtio.ko kernel/net/9p/9pnet.ko kernel/drivers/virtio/virtio_ring.ko
kernel/fs/netfs/netfs.ko:
kernel/fs/fscache/fscache.ko: kernel/fs/netfs/netfs.ko
kernel/fs/9p/9p.ko: kernel/net/9p/9pnet.ko kernel/fs/fscache/fscache.ko kernel/fs/netfs/netfs.ko
kernel/net/can/can.ko:
kernel/net/can/can-raw.ko: kernel/net/can/can.ko
kernel/drivers/net/can/dev/can-dev.ko:
kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko
"""


def test_load_order_puts_dependencies_first_once_each() -> None:
    order = vm.module_load_order(["9p", "9pnet_virtio", "virtio_pci", "can-raw", "vcan"], MODULES_DEP)
    assert len(order) == len(set(order)) == 12
    deps = {p: d.split() for p, _, d in (line.partition(":") for line in MODULES_DEP.splitlines())}
    for i, path in enumerate(order):
        assert set(deps[path]) <= set(order[:i]), path


def test_builtin_and_optional_modules_are_skipped_and_unknown_ones_fail() -> None:
    order = vm.module_load_order(["overlay", "vcan", "can_gw"], MODULES_DEP, "kernel/fs/overlayfs/overlay.ko\n",
                                 optional=["can-gw"])
    assert order == ["kernel/drivers/net/can/dev/can-dev.ko", "kernel/drivers/net/can/vcan.ko"]
    with pytest.raises(vm.VMError, match="can_gw"):
        vm.module_load_order(["can_gw"], MODULES_DEP)


def test_dependency_cycle_and_dangling_dependency_are_errors() -> None:
    with pytest.raises(vm.VMError, match="cycle"):
        vm.module_load_order(["a"], "a.ko: b.ko\nb.ko: a.ko\n")
    with pytest.raises(vm.VMError, match="no entry"):
        vm.module_load_order(["a"], "a.ko: missing.ko\n")


def test_the_tools_wanted_modules_resolve_against_a_debian_like_tree() -> None:
    dep = MODULES_DEP + "kernel/fs/overlayfs/overlay.ko:\nkernel/net/can/can-bcm.ko: kernel/net/can/can.ko\n"
    order = vm.module_load_order(vm.WANTED_MODULES, dep, "", vm.OPTIONAL_MODULES)
    names = [p.rsplit("/", 1)[1] for p in order]
    assert names.index("vcan.ko") > names.index("can-dev.ko")
    assert names.index("9p.ko") > names.index("netfs.ko")
    assert "can-bcm.ko" in names


# ---------------------------------------------------------------------------------------------------- cpio newc


def test_cpio_round_trip_and_alignment() -> None:
    w = vm.CpioWriter()
    w.add_dir("bin")
    w.add_file("bin/busybox", b"\x7fELF" + b"x" * 1001, 0o755)
    w.add_symlink("bin/sh", "busybox")
    w.add_chardev("dev/console", 5, 1)
    w.add_file("init", b"#!/bin/sh\n", 0o755)
    w.add_file("empty", b"")
    archive = w.getvalue()
    assert len(archive) % 512 == 0
    entries = vm.read_cpio_newc(archive)
    assert [(n, oct(m)) for n, m, _ in entries] == [
        ("bin", oct(0o40755)),
        ("bin/busybox", oct(0o100755)),
        ("bin/sh", oct(0o120777)),
        ("dev/console", oct(0o20600)),
        ("init", oct(0o100755)),
        ("empty", oct(0o100644)),
    ]
    data = {n: d for n, _, d in entries}
    assert data["bin/busybox"] == b"\x7fELF" + b"x" * 1001
    assert data["bin/sh"] == b"busybox"
    # the console device numbers: rdevmajor/rdevminor fields of its header
    off = archive.index(b"dev/console\0") - 110
    assert int(archive[off + 6 + 8 * 9 : off + 6 + 8 * 10], 16) == 5
    assert int(archive[off + 6 + 8 * 10 : off + 6 + 8 * 11], 16) == 1


@pytest.mark.skipif(shutil.which("cpio") is None, reason="cpio(1) not installed (apt-get install cpio)")
def test_cpio_tool_lists_the_archive(tmp_path: Path) -> None:
    w = vm.CpioWriter()
    w.add_dir("lib")
    w.add_file("lib/a.ko", b"a" * 77)
    w.add_symlink("lib/b", "a.ko")
    (tmp_path / "x.cpio").write_bytes(w.getvalue())
    r = subprocess.run(["cpio", "-t", "-F", str(tmp_path / "x.cpio")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["lib", "lib/a.ko", "lib/b"]


def test_initramfs_holds_init_busybox_console_and_the_load_order() -> None:
    image = vm.build_initramfs(b"BUSYBOX", [("can.ko", b"C"), ("vcan.ko", b"V")], vm.render_init_script())
    entries = {n: (m, d) for n, m, d in vm.read_cpio_newc(image)}
    assert entries["init"][0] == 0o100755 and entries["init"][1].startswith(b"#!/bin/busybox sh\n")
    assert entries["bin/busybox"] == (0o100755, b"BUSYBOX")
    assert entries["dev/console"][0] & 0o170000 == 0o020000
    assert entries["lib/modules/load-order"][1] == b"can.ko\nvcan.ko\n"
    assert entries["lib/modules/vcan.ko"][1] == b"V"


# ---------------------------------------------------------------------------------------- environment, scripts


def test_environment_filter_keeps_what_matters_only() -> None:
    env = {
        "PATH": "/usr/bin", "VIRTUAL_ENV": "/v", "PYTHONPATH": "/p", "HOME": "/root", "ABS_X": "1", "CAN_IF": "vcan0",
        "AWS_SECRET_ACCESS_KEY": "no", "SSH_AUTH_SOCK": "/s", "DISPLAY": ":0", "bad-name": "x", "ABS_NUL": "a\0b",
        "MY_VAR": "m",
    }  # fmt: skip
    assert vm.filter_env(env) == {
        "ABS_X": "1", "CAN_IF": "vcan0", "HOME": "/root", "PATH": "/usr/bin", "PYTHONPATH": "/p", "VIRTUAL_ENV": "/v",
    }  # fmt: skip
    assert vm.filter_env(env, extra=["MY_VAR"])["MY_VAR"] == "m"


def test_run_script_runs_the_command_with_env_cwd_and_reports_its_exit_code(tmp_path: Path) -> None:
    work = tmp_path / "work dir"
    work.mkdir()
    rw = tmp_path / "rw"
    rw.mkdir()
    code = "import os,sys; print(os.getcwd()); print(os.environ['ABS_Q']); print('oops', file=sys.stderr); sys.exit(3)"
    script = vm.render_run_script([sys.executable, "-c", code], str(work), {"ABS_Q": "it's a \"$test\" `x`"}, str(rw))
    (tmp_path / "run.sh").write_text(script)
    r = subprocess.run(["sh", str(tmp_path / "run.sh")], timeout=60, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout == "" and r.stderr == ""
    assert (rw / "started").exists()
    assert (rw / "stdout").read_text().splitlines() == [str(work), "it's a \"$test\" `x`"]
    assert (rw / "stderr").read_text() == "oops\n"
    assert (rw / "rc").read_text().strip() == "3"
    assert not (rw / "rc.tmp").exists()


def test_run_script_reports_a_missing_working_directory(tmp_path: Path) -> None:
    script = vm.render_run_script(["true"], str(tmp_path / "nope"), {}, str(tmp_path))
    (tmp_path / "run.sh").write_text(script)
    subprocess.run(["sh", str(tmp_path / "run.sh")], timeout=60, check=True)
    assert (tmp_path / "rc").read_text().strip() == "125"
    assert "cannot cd" in (tmp_path / "stderr").read_text()


def test_init_script_is_valid_sh(tmp_path: Path) -> None:
    text = vm.render_init_script()
    assert "@" not in text.replace("$@", "")
    (tmp_path / "init").write_text(text)
    subprocess.run(["sh", "-n", str(tmp_path / "init")], timeout=30, check=True)
    assert "type vcan" in text and "poweroff -f" in text
    assert text.index('mtu 72') < text.index('ip link set "vcan$i" up')  # CAN FD links (set while down)


def test_qemu_command_is_tcg_one_cpu_no_network_read_only_root(tmp_path: Path) -> None:
    cmd = vm.qemu_command("qemu", tmp_path / "k", tmp_path / "i", tmp_path / "rw", tmp_path / "c.log")
    joined = " ".join(cmd)
    assert cmd[cmd.index("-accel") + 1] == "tcg"
    assert cmd[cmd.index("-smp") + 1] == "1"
    assert cmd[cmd.index("-m") + 1] == "1G"
    assert cmd[cmd.index("-nic") + 1] == "none"
    assert "path=/,readonly=on" in joined and f"path={tmp_path / 'rw'}," in joined


def test_cli_parses_options_and_the_command_after_double_dash() -> None:
    ns, cmd = vm._parse_args(["--timeout", "5", "--vcan", "2", "--", "python", "-m", "pytest", "--", "x"])
    assert (ns.timeout, ns.vcan, cmd) == (5.0, 2, ["python", "-m", "pytest", "--", "x"])
    with pytest.raises(SystemExit):
        vm._parse_args(["--timeout", "5"])


# ------------------------------------------------------------------------------------------ running, no VM / VM


def test_with_host_vcan_the_command_runs_directly(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys.modules[vm.run_in_vm.__module__], "host_has_vcan", lambda: True)  # where it is looked up
    r = vm.run_in_vm([sys.executable, "-c", "import sys; print('hi'); sys.exit(4)"], timeout_s=60)
    assert (r.returncode, r.stdout, r.in_vm) == (4, "hi\n", False)
    r = vm.run_in_vm([sys.executable, "-c", "import time; time.sleep(30)"], timeout_s=0.5)
    assert r.returncode == vm.EXIT_TIMEOUT and "timeout" in r.stderr


@pytest.mark.slow
def test_a_real_guest_boots_with_vcan_and_reports_output_and_exit_code() -> None:
    """About 5 s with a warm cache (first run: ~72 MB download). Skipped where qemu cannot be installed."""
    if vm.host_has_vcan():
        pytest.skip("this kernel has vcan0: the tool runs commands directly, no VM to test")
    try:
        vm.ensure_qemu()
    except vm.VMError as e:
        pytest.skip(f"qemu not available: {e}")
    cmd = ["sh", "-c", "cat /sys/class/net/vcan0/type /sys/class/net/vcan1/type; pwd; echo err >&2; exit 3"]
    r = vm.run_in_vm(cmd, timeout_s=180, vcan_count=2)
    assert r.returncode == 3, r.stderr
    assert r.stdout.split() == ["280", "280", os.getcwd()]
    assert r.stderr == "err\n"
    assert r.in_vm and r.boot_s is not None and r.boot_s < r.total_s
