"""The Dockerfile's build, install and start steps, run without a Docker engine: the COPY'd
sources into a build context, its `pip wheel` line, its `pip install` line into a truly fresh
venv (no system site-packages), then its CMD on loopback and its HEALTHCHECK."""

from __future__ import annotations

import ast
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import pytest
from localserver import free_port

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = (ROOT / "Dockerfile").read_text()
WALK = ROOT / "service" / "examples" / "walk.bvh"
WAVE = ROOT / "service" / "examples" / "wave.bvh"


def _instructions(dockerfile: str = DOCKERFILE) -> list[tuple[str, str]]:
    text = re.sub(r"\\\n\s*", " ", dockerfile)  # line continuations
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            op, _, rest = line.partition(" ")
            out.append((op.upper(), rest.strip()))
    return out


def _imports_torch(source: str) -> bool:
    """Whether a module imports torch at its top level (a torch-only module)."""
    tree = ast.parse(source)
    for node in tree.body:
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "torch" for a in node.names):
            return True
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "torch":
            return True
    return False


def test_the_train_distribution_holds_the_torch_code(tmp_path: Path) -> None:
    """train/ builds dmin-train: dmin.training and dmin.export only (no dmin/__init__.py, which
    is dmin-serve's), every torch-importing module of the repository among them."""
    out = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "--wheel-dir", str(out), str(ROOT / "train")],
        check=True, timeout=600,
    )
    (whl,) = out.glob("dmin_train-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    mods = {n for n in names if n.endswith(".py")}
    assert mods == {f"dmin/training/{p.name}" for p in (ROOT / "training").glob("*.py")} | {
        f"dmin/export/{p.name}" for p in (ROOT / "export").glob("*.py")
    }
    torch_code = {
        str(p.relative_to(ROOT))
        for top in ("dmin", "motion", "ik", "service", "evaluation")
        for p in (ROOT / top).rglob("*.py")
        if _imports_torch(p.read_text())
    }
    assert not torch_code, torch_code


def test_dmin_train_without_the_train_install_says_how(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from dmin import cli

    real = cli.importlib.import_module

    def service_only(name: str) -> object:
        if name in ("dmin.training.cli", "dmin.export.cli"):
            package = name.rpartition(".")[0]
            raise ModuleNotFoundError(f"No module named {package!r}", name=package)
        return real(name)

    monkeypatch.setattr(cli.importlib, "import_module", service_only)
    assert cli.main(["train", "generator", "--cache", "x"]) == 2
    assert "pip install -e '.[train]' -e ./train" in capsys.readouterr().err
    assert cli.main(["export", "--random", "x.bvh"]) == 2


def test_a_broken_import_is_not_hidden(monkeypatch: pytest.MonkeyPatch) -> None:
    from dmin import cli

    real = cli.importlib.import_module

    def broken(name: str) -> object:
        if name == "dmin.training.cli":
            raise ModuleNotFoundError("No module named 'numpyy'", name="numpyy")
        return real(name)

    monkeypatch.setattr(cli.importlib, "import_module", broken)
    with pytest.raises(ModuleNotFoundError, match="numpyy"):
        cli.build_parser()


def test_dockerfile_shape() -> None:
    ins = _instructions()
    froms = [a for op, a in ins if op == "FROM"]
    assert len(froms) == 2 and all(f.startswith("python:3.11-slim") for f in froms)
    final = ins[[i for i, (op, _) in enumerate(ins) if op == "FROM"][-1] :]
    users = [a for op, a in final if op == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert ("EXPOSE", "8000") in final
    health = [a for op, a in final if op == "HEALTHCHECK"]
    assert health and "/health" in health[0]
    cmd = [a for op, a in final if op == "CMD"][-1]
    assert cmd.replace(" ", "") == '["dmin","serve","--host","0.0.0.0"]'
    installs = [a for op, a in final if op == "RUN" and "pip install" in a]
    # the service and the jit extra (numba), nothing else: no torch
    assert len(installs) == 1 and re.findall(r"\[([^\]]*)\]", installs[0]) == ["jit"]
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["jit"]
    assert [re.split(r"[<>=!~ ;]", r)[0] for r in extra] == ["numba"]


def _build_wheel(tmp_path: Path, build: list[tuple[str, str]]) -> Path:
    """The build stage: COPY into a context, then its pip wheel line; the one wheel."""
    ctx = tmp_path / "src"
    ctx.mkdir()
    wheels = tmp_path / "wheels"
    for op, arg in build:
        if op == "COPY":
            *srcs, _dst = shlex.split(arg)
            for s in srcs:
                src = ROOT / s
                if src.is_dir():
                    shutil.copytree(src, ctx / s, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
                else:
                    shutil.copy2(src, ctx / s)
        elif op == "RUN":
            cmd = arg.replace("/wheels", str(wheels))
            cmd = re.sub(r"^pip ", f"{shlex.quote(sys.executable)} -m pip ", cmd)
            subprocess.run(cmd, shell=True, cwd=ctx, check=True, timeout=600)
    whl = sorted(wheels.glob("*.whl"))
    assert len(whl) == 1
    return whl[0]


def _install(tmp_path: Path, whl: Path, final: list[tuple[str, str]]) -> Path:
    """The final stage's install line in a fresh venv (no system site-packages); its python."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    vpy = venv / "bin" / "python"
    for op, arg in final:
        if op == "RUN" and "pip install" in arg:
            cmd = arg.replace("/wheels/*.whl", shlex.quote(str(whl)))
            cmd = cmd.split("&&")[0]  # the rest only removes the wheels folder
            cmd = re.sub(r"^pip ", f"{shlex.quote(str(vpy))} -m pip ", cmd.strip())
            subprocess.run(cmd, shell=True, check=True, timeout=1200)
    return vpy


def _serve_one(tmp_path: Path, vpy: Path, env: dict[str, str], final: list[tuple[str, str]]) -> str:
    """CMD on loopback, the HEALTHCHECK until it passes, one walk -> wave transition in BVH;
    the server's log."""
    port = free_port()
    env = {**env, "DMIN_PORT": str(port)}
    run_dir = tmp_path / "run"  # not the repository: the installed package must be used
    run_dir.mkdir()
    log_path = tmp_path / "serve.log"
    log = open(log_path, "wb")
    proc = subprocess.Popen(
        [str(vpy.parent / "dmin"), "serve", "--host", "127.0.0.1"], cwd=run_dir, env=env, stdout=log, stderr=subprocess.STDOUT
    )
    try:
        health = [a for op, a in final if op == "HEALTHCHECK"][0]
        check = health.split("CMD", 1)[1].strip().replace("127.0.0.1:8000", f"127.0.0.1:{port}")
        check = re.sub(r"^python ", f"{shlex.quote(str(vpy))} ", check)
        deadline = time.monotonic() + 120  # a busy CI machine starts slowly
        ok = False
        while time.monotonic() < deadline and proc.poll() is None:
            if subprocess.run(check, shell=True, cwd=run_dir, capture_output=True).returncode == 0:
                ok = True
                break
            time.sleep(0.2)
        assert ok, log_path.read_text()
        client = (
            "import json, sys, time, urllib.request as u\n"
            f"base = 'http://127.0.0.1:{port}'\n"
            "for _ in range(200):\n"
            "    try:\n"
            "        if u.urlopen(base + '/ready', timeout=2).status == 200: break\n"
            "    except Exception: time.sleep(0.05)\n"
            f"body = json.dumps({{'before': {{'bvh': open({str(WALK)!r}).read()}}, 'after': {{'bvh': open({str(WAVE)!r}).read()}},"
            " 'frames': 10, 'output': 'bvh'}).encode()\n"
            "r = u.urlopen(u.Request(base + '/interpolate', body, {'content-type': 'application/json'}), timeout=30)\n"
            "d = json.load(r)\n"
            "assert d['frames'] == 10 and d['bvh'].startswith('HIERARCHY'), d\n"
            "print('ok')\n"
        )
        out = subprocess.run([str(vpy), "-c", client], cwd=run_dir, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr + log_path.read_text()
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    return log_path.read_text()


def _stages() -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    ins = _instructions()
    first_from = [i for i, (op, _) in enumerate(ins) if op == "FROM"]
    return ins[first_from[0] : first_from[1]], ins[first_from[1] :]


def _server_env(onnx_pair: tuple[Path, Path], whl: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DMIN_", "NUMBA_"))}
    shipped = [n for n in zipfile.ZipFile(whl).namelist() if n.startswith("dmin/service/models/") and n.endswith(".onnx")]
    if len(shipped) < 2:  # the lead ships service/models/*.onnx; until then the test pair
        env["DMIN_GENERATOR_PATH"], env["DMIN_AIN_PATH"] = str(onnx_pair[0]), str(onnx_pair[1])
    return env


# The image's paths, for the emulation: its kernels' folder, and the writable cache at /tmp.
_IMAGE_PATHS = ("/opt/dmin/numba", "/tmp/numba")


def _image_env(final: list[tuple[str, str]], paths: dict[str, str]) -> dict[str, str]:
    """The final stage's ENV, its paths mapped into the test's folder."""
    env: dict[str, str] = {}
    for op, arg in final:
        if op == "ENV":
            for a, b in paths.items():
                arg = arg.replace(a, b)
            env.update(kv.split("=", 1) for kv in shlex.split(arg))
    return env


@pytest.mark.slow
def test_build_install_start_in_a_fresh_venv(tmp_path: Path, onnx_pair: tuple[Path, Path]) -> None:
    """The Dockerfile's build stage, then its final stage in a fresh venv: the install, the
    kernels compiled into the image's folder, and CMD with the image's environment. The server
    copies the kernels into NUMBA_CACHE_DIR and loads them: numba writes nothing new there (the
    folder equals the image's afterwards), so a new container compiles nothing."""
    build, final = _stages()
    whl = _build_wheel(tmp_path, build)
    names = zipfile.ZipFile(whl).namelist()
    assert "dmin/service/examples/walk.bvh" in names and "dmin/service/examples/LICENSE.md" in names
    # One import namespace: nothing but dmin/ (and the dist-info) at the wheel's top level.
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"dmin"}, tops
    # No torch code in the service's wheel (training and export are dmin-train), nor test harness.
    with zipfile.ZipFile(whl) as z:
        torch_modules = [n for n in names if n.endswith(".py") and _imports_torch(z.read(n).decode())]
    assert not torch_modules, torch_modules
    assert not [n for n in names if n.startswith(("dmin/training/", "dmin/export/")) or "localserver" in n]

    vpy = _install(tmp_path, whl, final)
    for absent in ("torch", "scipy"):
        assert subprocess.run([str(vpy), "-c", f"import {absent}"], capture_output=True).returncode != 0, absent
    imports = subprocess.run(
        [str(vpy), "-c", "import dmin.service.app, dmin.evaluation.cli, dmin.cli, numba; dmin.cli.build_parser()"],
        cwd=tmp_path, capture_output=True, text=True,
    )
    assert imports.returncode == 0, imports.stderr
    train = subprocess.run([str(vpy.parent / "dmin"), "train", "--help"], cwd=tmp_path, capture_output=True, text=True)
    assert train.returncode == 2 and "pip install -e '.[train]' -e ./train" in train.stderr, train.stderr

    paths = {p: str(tmp_path / p.strip("/").replace("/", "-")) for p in _IMAGE_PATHS}
    image_env = _image_env(final, paths)
    env = {**_server_env(onnx_pair, whl), **image_env}
    for op, arg in final:  # the RUN lines after the install (not the user's creation: root's)
        if op == "RUN" and "pip install" not in arg and not arg.startswith("useradd"):
            for a, b in paths.items():
                arg = arg.replace(a, b)
            cmd = arg.replace(" python -c", f" {shlex.quote(str(vpy))} -c")
            subprocess.run(f"env {cmd}", shell=True, check=True, timeout=1200, env=env, cwd=tmp_path)  # not the repository's dmin/
    seed, cache = Path(image_env["DMIN_JIT_CACHE_SEED"]), Path(image_env["NUMBA_CACHE_DIR"])
    image = {p.relative_to(seed): p.read_bytes() for p in seed.rglob("*") if p.is_file()}
    assert any(str(p).endswith(".nbc") for p in image), "no compiled kernel in the image's folder"
    log = _serve_one(tmp_path, vpy, env, final)
    assert "compiled kernels ready" in log and f"{len(image)} files copied" in log, log
    after = {p.relative_to(cache): p.read_bytes() for p in cache.rglob("*") if p.is_file()}
    assert after == image
