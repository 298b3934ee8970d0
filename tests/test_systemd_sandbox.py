"""The unit's sandbox claims, checked on the real numeric stack without a running systemd.

- MemoryDenyWriteExecute=yes: systemd 252 implements it as a seccomp filter (mmap with PROT_WRITE|PROT_EXEC,
  mprotect/pkey_mprotect with PROT_EXEC -> EPERM). The same filter is installed here by hand, then numpy,
  scipy, OpenCV, pyserial, paho and an onnxruntime inference run under it.
- SystemCallFilter=~@resources with SystemCallErrorNumber=EPERM: onnxruntime with default thread options
  calls sched_setaffinity; refused with EPERM it carries on (without the errno setting systemd would kill the
  process with SIGSYS).
- PrivateUsers=yes keeps device access through the video/dialout groups: an unmapped supplementary group
  still counts in the kernel's permission check inside a user namespace.
"""

import importlib.util
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

from tests.test_install import REPO
from tests.test_systemd_unit import parse_unit

SYSCALLS = {
    "x86_64": {"mmap": 9, "mprotect": 10, "pkey_mprotect": 329, "sched_setaffinity": 203},
    "aarch64": {"mmap": 222, "mprotect": 226, "pkey_mprotect": 288, "sched_setaffinity": 122},
}

# Installs the filter, then execs the Python given on the command line. seccomp filters survive execve.
SECCOMP_LAUNCHER = textwrap.dedent("""
    import ctypes, os, struct, sys
    nr = {nr!r}
    LD, JEQ, JSET, AND, RET = 0x20, 0x15, 0x45, 0x54, 0x06
    ALLOW, EPERM = 0x7fff0000, 0x00050000 | 1
    PROT_WRITE, PROT_EXEC, ARG2 = 2, 4, 16 + 2 * 8          # seccomp_data.args[2], low 32 bits
    code = [("ld", 0), ("jeq", nr["mmap"], "mmap"), ("jeq", nr["mprotect"], "prot"),
            ("jeq", nr["pkey_mprotect"], "prot"), ("jeq", nr["sched_setaffinity"], "deny"), ("ret", ALLOW),
            "mmap", ("ld", ARG2), ("and", PROT_WRITE | PROT_EXEC), ("jeq", PROT_WRITE | PROT_EXEC, "deny"),
            ("ret", ALLOW),
            "prot", ("ld", ARG2), ("jset", PROT_EXEC, "deny"), ("ret", ALLOW),
            "deny", ("ret", EPERM)]
    labels, flat = {{}}, []
    for c in code:
        if isinstance(c, str):
            labels[c] = len(flat)
        else:
            flat.append(c)
    ops = {{"ld": LD, "and": AND, "ret": RET, "jeq": JEQ, "jset": JSET}}
    prog = b"".join(struct.pack("HBBI", ops[c[0]], labels[c[2]] - i - 1 if len(c) == 3 else 0, 0, c[1])
                    for i, c in enumerate(flat))
    buf = ctypes.create_string_buffer(prog)
    class Prog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]
    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.prctl(38, 1, 0, 0, 0) == 0                             # PR_SET_NO_NEW_PRIVS
    p = Prog(len(flat), ctypes.cast(buf, ctypes.c_void_p))
    if libc.prctl(22, 2, ctypes.byref(p), 0, 0) != 0:                  # PR_SET_SECCOMP, SECCOMP_MODE_FILTER
        sys.exit("seccomp: errno %d" % ctypes.get_errno())
    os.execv(sys.executable, [sys.executable] + sys.argv[1:])
""")

WORKLOAD = textwrap.dedent("""
    import mmap, os
    try:
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        print("FILTER-INACTIVE")
    except OSError:
        print("wx-refused")
    import numpy as np, scipy.ndimage, cv2, serial, paho.mqtt.client
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper
    weights = np.random.default_rng(0).standard_normal((8, 3, 3, 3)).astype(np.float32)
    w = numpy_helper.from_array(weights, "w")
    graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]),
         helper.make_node("Relu", ["c"], ["y"])],
        "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 98, 98])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8, 98, 98])], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()
    x = np.random.default_rng(1).random((1, 3, 98, 98), dtype=np.float32)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2                                  # as [depth] threads sets it
    y = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    y_default = ort.InferenceSession(model, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    assert np.allclose(y, y_default)
    img = cv2.GaussianBlur(cv2.resize(np.zeros((480, 640), np.uint8), (320, 240)), (5, 5), 1.0)
    a = np.random.default_rng(2).standard_normal((200, 200))
    np.linalg.svd(a)
    scipy.ndimage.median_filter(a, 3)
    print("stack-ok", y.shape)
""")


def _have(*modules):
    # find_spec, not import: these imports take seconds and the skip conditions run at collection.
    return all(importlib.util.find_spec(m) is not None for m in modules)


@pytest.mark.skipif(
    platform.machine() not in SYSCALLS, reason=f"syscall numbers for {platform.machine()} not listed"
)
@pytest.mark.skipif(
    not _have("onnx", "onnxruntime", "cv2"), reason="needs onnx (to build a graph), onnxruntime, cv2"
)
def test_numeric_stack_runs_under_memory_deny_write_execute(tmp_path):
    (tmp_path / "launch.py").write_text(SECCOMP_LAUNCHER.format(nr=SYSCALLS[platform.machine()]))
    (tmp_path / "work.py").write_text(WORKLOAD)
    proc = subprocess.run(
        [sys.executable, str(tmp_path / "launch.py"), str(tmp_path / "work.py")],
        check=False,
        capture_output=True,
        text=True,
        timeout=180,
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert "wx-refused" in proc.stdout, "the filter was not active: the test proved nothing"
    assert "stack-ok" in proc.stdout
    if (os.cpu_count() or 1) > 1:
        # The session left at default threads asked for CPU affinity and was refused, harmlessly.
        assert "pthread_setaffinity_np failed" in proc.stderr, proc.stderr[-2000:]


def test_unit_relies_on_what_this_file_checks():
    unit = parse_unit((REPO / "systemd/nocturne.service").read_text())
    assert ("Service", "MemoryDenyWriteExecute", "yes") in unit
    assert ("Service", "SystemCallErrorNumber", "EPERM") in unit
    assert ("Service", "PrivateUsers", "yes") in unit


@pytest.mark.skipif(
    os.geteuid() != 0 or not (shutil.which("setpriv") and shutil.which("unshare")),
    reason="needs root, setpriv and unshare (util-linux) to drop to a user and make a userns",
)
def test_private_users_keeps_group_device_access():
    # A stand-in for /dev/video0 (root:video 0660); a real device node behaves the same for this check.
    # Not under tmp_path: pytest's base directory is 0700, which "nobody" cannot traverse.
    with tempfile.TemporaryDirectory(prefix="nocturne-userns-") as d:
        os.chmod(d, 0o755)
        _check_group_access(Path(d) / "video0")


def _check_group_access(node):
    node.write_text("frame")
    import grp

    video_gid = grp.getgrnam("video").gr_gid
    os.chown(node, 0, video_gid)
    node.chmod(0o660)

    def read_as(groups):
        return subprocess.run(
            [
                "setpriv",
                "--reuid=65534",
                "--regid=65534",
                *groups,
                "--inh-caps=-all",
                "unshare",
                "--user",
                "sh",
                "-c",
                f"grep Groups /proc/self/status; cat {node}",
            ],
            check=False,
            capture_output=True,
            text=True,
            timeout=30,
        )

    inside = read_as([f"--groups={video_gid}"])
    assert inside.returncode == 0 and "frame" in inside.stdout, inside.stderr
    # Inside the namespace the group shows as unmapped (65534), yet the read above succeeded.
    assert "65534" in inside.stdout and str(video_gid) not in inside.stdout.split("Groups:")[1].split("\n")[0]
    outside = read_as(["--clear-groups"])
    assert outside.returncode != 0 and "Permission denied" in outside.stderr


@pytest.mark.skipif(
    os.geteuid() != 0 or not shutil.which("unshare"), reason="needs root and unshare to mount /proc"
)
@pytest.mark.skipif(not _have("onnxruntime"), reason="needs onnxruntime")
def test_proc_subset_pid_would_blind_onnxruntime_cpu_detection():
    # Why the unit has no ProcSubset=pid: with /proc mounted subset=pid, onnxruntime cannot read
    # /proc/cpuinfo and falls back to generic kernels. If this test ever fails, ORT stopped needing it:
    # add ProcSubset=pid to the unit (0.1 less exposure).
    code = "import onnxruntime; onnxruntime.InferenceSession"
    script = (
        "mount -t proc -o subset=pid,hidepid=invisible proc /proc && test ! -e /proc/cpuinfo && "
        f"exec {sys.executable} -c '{code}'"
    )
    proc = subprocess.run(
        ["unshare", "--mount", "--propagation", "private", "sh", "-c", script],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    if proc.returncode != 0 and "mount" in proc.stderr and "cpuinfo" not in proc.stderr:
        pytest.skip(f"cannot mount /proc with subset=pid here: {proc.stderr.strip()}")
    assert "cpuinfo" in proc.stderr, proc.stdout + proc.stderr
    assert ("Service", "ProcSubset", "pid") not in parse_unit((REPO / "systemd/nocturne.service").read_text())
