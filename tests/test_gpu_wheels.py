"""scripts/gpu_wheels.py's check of a wheel set for the GPU machine, on tiny wheels written here: a missing
dependency, a version the set does not meet and a requirement for another platform are told apart."""

import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import gpu_wheels as gw  # noqa: E402


def wheel(folder: Path, name: str, version: str, *requires: str) -> None:
    meta = f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n" + "".join(f"Requires-Dist: {r}\n" for r in requires)
    with zipfile.ZipFile(folder / f"{name.replace('-', '_')}-{version}-py3-none-any.whl", "w") as z:
        z.writestr(f"{name.replace('-', '_')}-{version}.dist-info/METADATA", meta)


def core_set(tmp_path: Path) -> Path:
    core = tmp_path / "core"
    core.mkdir()
    for spec in gw.CORE:  # every pinned package, needing nothing
        name, _, version = spec.partition("==")
        wheel(core, name.split(">=")[0], version or "4.0")
    return core


def test_a_complete_set_passes_and_the_machine_counts(tmp_path, capsys):
    core = core_set(tmp_path)
    wheel(core, "absl-py", "2.5.1")
    wheel(core, "needs-things", "1.0", "absl-py>=2", "numpy>=1.21", "torch>=2.0", "pywin32; sys_platform == 'win32'",
          "warp-lang>=1.5")
    assert gw.check(core, "1.20.1") == []
    assert "assumed on the machine: numpy>=1.21" in capsys.readouterr().out  # the machine's numpy: not checked


def test_a_missing_dependency_and_an_unmet_version_are_named(tmp_path):
    core = core_set(tmp_path)
    wheel(core, "needs-things", "1.0", "etils[epath]", "torch>=2.12", "warp-lang>=1.5")
    problems = gw.check(core, None)
    assert any("etils" in p and "not in the set" in p for p in problems)
    assert any("torch>=2.12" in p and "has 2.11" in p for p in problems)
    assert any("warp-lang" in p for p in problems)  # no warp parts gathered


def test_a_pinned_package_without_a_wheel_is_named(tmp_path):
    core = core_set(tmp_path)
    next(core.glob("coacd-*.whl")).unlink()
    assert gw.check(core, "1.20.1") == ["coacd==1.0.14: no wheel in " + str(core)]
