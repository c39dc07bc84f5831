"""Every command line says its version."""

import pytest


@pytest.mark.parametrize(
    "main, prog",
    [
        ("skyline_gimbal.cli", "skyline-gimbal"),
        ("firmware_app.cli", "skyline-gimbal"),
        ("skyline_sim.cli", "skyline-gimbal"),
        ("offline_geometry.cli", "skyline-geometry"),
        ("skyline_tools.train_seg.__main__", "skyline-train-seg"),
    ],
)
def test_version(main, prog, capsys):
    import importlib
    from importlib.metadata import version

    mod = importlib.import_module(main)
    with pytest.raises(SystemExit) as e:
        mod.main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"{prog} {version('skyline-gimbal')}"
