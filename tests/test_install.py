"""A clean install anywhere: pyproject declares what the code imports, one cv2 wheel, the LICENSE,
and the wheel ships what its READMEs show."""

from __future__ import annotations

import ast
import fnmatch
import importlib.metadata as md
import re
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared(reqs: list[str]) -> set[str]:
    return {_norm(re.split(r"[\s<>=!~;\[]", r, maxsplit=1)[0]) for r in reqs}


def imported_modules() -> dict[str, set[str]]:
    """Top-level third-party modules imported anywhere in hifvla_ms -> the files importing them."""
    out: dict[str, set[str]] = {}
    for path in (ROOT / "hifvla_ms").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top != "hifvla_ms":
                    out.setdefault(top, set()).add(str(path.relative_to(ROOT)))
    return out


def test_every_import_is_declared_in_pyproject():
    core = _declared(PYPROJECT["project"]["dependencies"])
    extras = set().union(*(_declared(v) for v in PYPROJECT["project"]["optional-dependencies"].values()))
    dists = md.packages_distributions()
    undeclared = {}
    for module, files in imported_modules().items():
        candidates = {_norm(d) for d in dists.get(module, [module])}
        if not candidates & (core | extras):
            undeclared[module] = sorted(files)
    assert not undeclared, f"imported but not declared in pyproject.toml: {undeclared}"
    assert {"scipy", "trimesh", "transforms3d", "imageio"} <= core


def test_one_cv2_wheel_the_one_sapien_requires():
    core = _declared(PYPROJECT["project"]["dependencies"])
    sapien_needs = _declared([r for r in md.requires("sapien") or [] if "extra" not in r])
    cv2_wheels = {d for d in core if d.startswith("opencv-")}
    assert cv2_wheels == {"opencv-python"} and "opencv-python" in sapien_needs


def test_license_file_matches_pyproject():
    assert PYPROJECT["project"]["license"] == "Apache-2.0"
    assert "LICENSE" in PYPROJECT["project"]["license-files"]
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text


def test_the_wheel_ships_every_file_the_shipped_readmes_link():
    patterns = PYPROJECT["tool"]["setuptools"]["package-data"]["hifvla_ms"]
    shipped = ROOT / "hifvla_ms" / "shipped_specs"
    readmes = [
        p
        for p in shipped.glob("*/*.md")
        if any(fnmatch.fnmatch(f"shipped_specs/{p.parent.name}/{p.name}", pat) for pat in patterns)
    ]
    assert readmes
    for readme in readmes:
        for link in re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", readme.read_text()):
            if "://" in link:
                continue
            rel = f"shipped_specs/{readme.parent.name}/{link}"
            assert (readme.parent / link).exists(), f"{readme} links the missing {link}"
            assert any(fnmatch.fnmatch(rel, pat) for pat in patterns), f"{rel} is not in package-data"


def _fake_venv(tmp_path: Path) -> Path:
    """A venv whose python is the system one (no torch) and whose pip logs its arguments and
    'installs' a torch module reporting the build the chosen index would give."""
    import os
    import shutil

    venv, site = tmp_path / "venv", tmp_path / "site"
    (venv / "bin").mkdir(parents=True)
    site.mkdir()
    real = shutil.which("python3", path="/usr/bin:/bin") or sys.executable
    (venv / "bin" / "python").write_text(
        f'#!/bin/sh\nPYTHONPATH="{site}" PYTHONNOUSERSITE=1 exec {real} -S "$@"\n'
    )
    (venv / "bin" / "pip").write_text(
        "#!/bin/sh\n"
        f'echo "$@" >> "{tmp_path}/pip.log"\n'
        f'mkdir -p "{site}/torch"\n'
        'case "$*" in *--index-url*) v=2.13.0+cpu; c=None ;; *) v=2.13.0+cu130; c="\'13.0\'" ;; esac\n'
        f'printf "__version__ = \'%s\'\\nclass version:\\n    cuda = %s\\n" "$v" "$c" > "{site}/torch/__init__.py"\n'
    )
    (tmp_path / "nogpu").mkdir()
    (tmp_path / "nogpu" / "nvidia-smi").write_text("#!/bin/sh\nexit 1\n")
    for f in (venv / "bin" / "python", venv / "bin" / "pip", tmp_path / "nogpu" / "nvidia-smi"):
        os.chmod(f, 0o755)
    return venv


def _install_torch(tmp_path: Path, index: str) -> str:
    import os
    import subprocess

    venv = _fake_venv(tmp_path)
    env = dict(os.environ, TORCH_CPU_INDEX=index, PATH=f"{tmp_path / 'nogpu'}:{os.environ['PATH']}")
    res = subprocess.run(
        ["bash", str(ROOT / "scripts" / "install_torch.sh"), str(venv)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    return res.stdout


def test_setup_passes_the_cpu_index_when_there_is_no_gpu(tmp_path):
    import functools
    import http.server
    import threading

    (tmp_path / "index" / "torch").mkdir(parents=True)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path / "index"))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        index = f"http://127.0.0.1:{server.server_address[1]}"
        out = _install_torch(tmp_path, index)
    finally:
        server.shutdown()
    assert (tmp_path / "pip.log").read_text().split() == [
        "install",
        "-q",
        "--index-url",
        index,
        "torch==2.13.0",
    ]
    assert "installed torch 2.13.0+cpu CPU build" in out


def test_setup_falls_back_to_the_configured_index_and_says_what_it_got(tmp_path):
    out = _install_torch(tmp_path, "http://127.0.0.1:1")  # nothing listens there
    assert (tmp_path / "pip.log").read_text().split() == ["install", "-q", "torch==2.13.0"]
    assert "unreachable" in out and "installed torch 2.13.0+cu130 CUDA 13.0 build" in out
    assert "warning: that is a CUDA build" in out
    # a second run with torch importable installs nothing (make setup stays fast)
    before = (tmp_path / "pip.log").read_text()
    import os
    import subprocess

    env = dict(os.environ, TORCH_CPU_INDEX="http://127.0.0.1:1")
    subprocess.run(
        ["bash", str(ROOT / "scripts" / "install_torch.sh"), str(tmp_path / "venv")], env=env, check=True
    )
    assert (tmp_path / "pip.log").read_text() == before
