"""The device-bundle tooling (scripts/device_bundle.py) on small made-up wheels: no network, no device."""

from __future__ import annotations

import base64
import csv
import hashlib
import importlib.util
import io
import zipfile
from pathlib import Path

SPEC = importlib.util.spec_from_file_location(
    "device_bundle", Path(__file__).resolve().parents[1] / "scripts" / "device_bundle.py"
)
bundle = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(bundle)

URDF = """<robot name="panda"><link name="l0"><visual><geometry>
<mesh filename="franka_description/meshes/visual/link0.glb"/></geometry></visual></link></robot>"""


def _wheel(
    path: Path, name: str, version: str, files: dict[str, bytes], requires: tuple[str, ...] = ()
) -> Path:
    dist = f"{name}-{version}"
    meta = f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n" + "".join(
        f"Requires-Dist: {r}\n" for r in requires
    )
    wheel = path / f"{dist}-py3-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as z:
        for n, data in files.items():
            z.writestr(n, data)
        z.writestr(f"{dist}.dist-info/METADATA", meta + "\nlong description\n")
        z.writestr(
            f"{dist}.dist-info/WHEEL", "Wheel-Version: 1.0\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
        )
        z.writestr(f"{dist}.dist-info/RECORD", "")
    return wheel


def test_trimmed_mani_skill_keeps_code_panda_and_table_only(tmp_path):
    src = _wheel(
        tmp_path,
        "mani_skill",
        "3.0.1",
        {
            "mani_skill/envs/sapien_env.py": b"x = 1\n",
            "mani_skill/assets/robots/panda/panda_v2.urdf": URDF.encode(),
            "mani_skill/assets/robots/panda/franka_description/meshes/visual/link0.glb": b"mesh",
            "mani_skill/assets/robots/panda/franka_description/meshes/visual/unused.glb": b"other",
            "mani_skill/assets/robots/xarm7/xarm.urdf": b"<robot/>",
            "mani_skill/assets/environment_maps/default.hdr": b"hdr",
            "mani_skill/utils/scene_builder/table/assets/table.glb": b"table",
            "mani_skill/utils/scene_builder/replicacad/assets/big.glb": b"scene",
            "mani_skill/utils/building/assets/grid_texture.png": b"grid",
            "mani_skill/utils/building/assets/floor_tiles.png": b"tiles",
        },
        requires=("mplib==0.1.1", "tyro>=0.8.5"),
    )
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    trimmed = bundle.trim_mani_skill(src, out_dir, ["gymnasium", "sapien"])
    with zipfile.ZipFile(trimmed) as z:
        names = set(z.namelist())
        meta = z.read("mani_skill-3.0.1.dist-info/METADATA").decode()
        record = list(csv.reader(io.StringIO(z.read("mani_skill-3.0.1.dist-info/RECORD").decode())))
        for path, digest, size in record[:-1]:  # every kept file with its real hash and size
            data = z.read(path)
            want = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
            assert digest == f"sha256={want}" and int(size) == len(data)
    assert {
        "mani_skill/envs/sapien_env.py",
        "mani_skill/assets/robots/panda/panda_v2.urdf",
        "mani_skill/assets/robots/panda/franka_description/meshes/visual/link0.glb",
        "mani_skill/utils/scene_builder/table/assets/table.glb",
        "mani_skill/utils/building/assets/grid_texture.png",
    } <= names
    assert not any(
        ("unused" in n or "xarm7" in n or "hdr" in n or "replicacad" in n or "tiles" in n) for n in names
    )
    assert "Requires-Dist: gymnasium" in meta and "Requires-Dist: sapien" in meta
    assert "mplib" not in meta and "tyro" not in meta and "long description" in meta


def test_dry_run_finds_a_missing_requirement_and_accepts_the_device_packages(tmp_path):
    # "numpy" is on the device (a placeholder wheel stands for it); "not-bundled-pkg" is nowhere.
    _wheel(tmp_path, "needs_numpy", "1.0", {"needs_numpy/__init__.py": b""}, requires=("numpy>=1.22",))
    ok, out = bundle.dry_run(tmp_path)
    assert ok, out
    _wheel(tmp_path, "needs_more", "1.0", {"needs_more/__init__.py": b""}, requires=("not-bundled-pkg",))
    ok, out = bundle.dry_run(tmp_path)
    assert not ok and "not-bundled-pkg" in out


def test_declared_but_never_imported_requirements_are_not_carried(tmp_path):
    # IPython declares jedi; nothing the check imports loads it, so it stays home and the dry run
    # lets a placeholder stand for it. PyAV is optional too: the device check runs without it.
    assert "jedi" in bundle.NOT_CARRIED and "av" in bundle.OPTIONAL
    _wheel(tmp_path, "needs_jedi", "1.0", {"needs_jedi/__init__.py": b""}, requires=("jedi>=0.16",))
    ok, out = bundle.dry_run(tmp_path)
    assert ok, out
