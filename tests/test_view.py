"""The episode viewer: library API, bad-input handling, a headless browser against the server, and
the offline HTML export (loaded from file:// with no network)."""

from __future__ import annotations

import shutil
import time

import h5py
import numpy as np
import pytest

from hifvla_ms.collection import CollectConfig, collect
from hifvla_ms.view import main as view_main
from hifvla_ms.viewer import (
    FORESIGHT_KEY,
    ViewerApp,
    ViewerInputError,
    export_html,
    list_episodes,
    load_episode,
)
from hifvla_ms.viewer.browser import chromium_path, headless_page, wait_for_client
from hifvla_ms.viewer.export import free_port
from hifvla_ms.viewer.panel import camera_image

TASK = "PressButtonsInOrder-v1"
needs_chromium = pytest.mark.skipif(
    chromium_path() is None, reason="no system Chromium (/usr/bin/chromium): `apt-get install -y chromium`"
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("viewdata")
    collect(
        CollectConfig(
            tasks=[TASK],
            episodes_per_task=1,
            num_envs=1,
            backend="cpu",
            image_size=64,
            cameras=["base"],
            out=out,
        )
    )
    return out


@pytest.fixture(scope="module")
def app(dataset):
    viewer = ViewerApp(dataset, host="127.0.0.1", port=free_port())
    yield viewer
    viewer.close()


def test_bad_input_exits_2_with_a_message(tmp_path, capsys, dataset):
    empty = tmp_path / "empty"
    empty.mkdir()
    not_hdf5 = tmp_path / "junk.h5"
    not_hdf5.write_text("not a dataset")
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = [1]
    renamed = tmp_path / "renamed"  # a dataset whose env id is not registered (a typo)
    renamed.mkdir()
    for src in dataset.glob(f"{TASK}*"):
        target = renamed / src.name
        target.write_bytes(src.read_bytes())
        if src.suffix == ".json":
            # the env id ends in the task id, plain or module-qualified (`module:TaskId`)
            target.write_text(src.read_text().replace(f'{TASK}"', 'PressButtonInOrder-v1"'))
    cases = {
        str(renamed): "unknown task id 'PressButtonInOrder-v1'. Did you mean 'PressButtonsInOrder-v1'",
        str(tmp_path / "missing.h5"): "does not exist",
        str(not_hdf5): "not a readable HDF5 file",
        str(foreign): "foreign.json is missing",
        str(empty): "holds no .h5 dataset files",
    }
    for arg, expected in cases.items():
        assert view_main([arg]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and expected in err and "Traceback" not in err
    assert view_main([str(dataset), "--episode", "5"]) == 2
    assert "out of range" in capsys.readouterr().err
    with pytest.raises(ViewerInputError, match="out of range"):
        ViewerApp(dataset, port=free_port(), episode=-1)


def test_scene_nodes_slider_and_events(app):
    names = set(app.node_poses())
    assert {"panda/panda_link0", "panda/panda_hand", "button_red/cap", "table-workspace"} <= names
    app.set_step(0)
    before = app.node_poses()
    app.set_step(40)
    after = app.node_poses()
    assert np.abs(after["panda/panda_hand"] - before["panda/panda_hand"]).max() > 0.01
    assert np.abs(after["panda/panda_link0"] - before["panda/panda_link0"]).max() < 1e-5  # the base is fixed
    # events: the three presses of a successful expert episode, in step order; jump walks through them
    events = app.events
    assert [e.label for e in events] == ["pressed_1st", "pressed_2nd", "pressed_3rd"]
    app.set_step(0)
    assert [app.jump_to_next_event() for _ in events] == [e.step for e in events]
    assert app.jump_to_next_event() is None
    app.set_step(10_000)
    assert app.step == app.focus.length  # clamped to the last state


def test_predicted_foresight_is_drawn_beside_actual_motion(dataset, tmp_path):
    ref = list_episodes(dataset)[0]
    plain = load_episode(ref)
    assert plain.foresight == {}
    one = camera_image(plain.rgb["base"], plain.motion["base"], None, 5)
    # add a made-up prediction under the documented key and check it is read and drawn as a second tile
    copy = tmp_path / "with_foresight"
    copy.mkdir()
    for suffix in (".h5", ".json"):
        shutil.copy(ref.h5_path.with_suffix(suffix), copy / f"{TASK}{suffix}")
    motion = plain.motion["base"]
    pred = np.repeat(motion[:, None], 4, axis=1) + 0.5
    with h5py.File(copy / f"{TASK}.h5", "a") as f:
        f[f"traj_0/{FORESIGHT_KEY}/base"] = pred.astype(np.float32)
    data = load_episode(list_episodes(copy)[0])
    assert data.foresight["base"].shape == (len(motion), 4, *motion.shape[1:])
    two = camera_image(data.rgb["base"], data.motion["base"], data.foresight["base"], 5)
    assert two.shape[0] == one.shape[0] and two.shape[1] > 2 * one.shape[1]
    assert not np.array_equal(two[:, -one.shape[1] :], one)  # the prediction tile has cyan arrows


@needs_chromium
def test_browser_connects_and_slider_moves_robot(app):
    app.set_step(0)
    with headless_page(1100, 750) as (page, log):
        page.goto(f"http://127.0.0.1:{app.server.get_port()}/")
        assert wait_for_client(app.server, timeout_s=60)
        page.get_by_text("Connected").wait_for(timeout=60_000)
        page.get_by_text("Jump to next event").wait_for(timeout=60_000)
        time.sleep(4)  # software GL: let the meshes upload and render
        shot0 = page.screenshot()
        before = app.node_poses()["panda/panda_hand"]
        # drag the step slider through the page: focus its thumb and press End (last step)
        thumb = page.get_by_role("slider").nth(1)
        thumb.focus()
        thumb.press("End")
        deadline = time.time() + 20
        while app.step == 0 and time.time() < deadline:
            time.sleep(0.1)
        assert app.step == app.focus.length
        assert np.abs(app.node_poses()["panda/panda_hand"] - before).max() > 0.01
        time.sleep(3)
        shot1 = page.screenshot()
        assert shot0 != shot1
        assert not log.page_errors, log.page_errors


@needs_chromium
def test_export_html_plays_offline(dataset, tmp_path):
    out = export_html(dataset, 0, tmp_path / "episode.html", stride=4)
    text = out.read_text()
    assert "__VISER_EMBED_DATA__" in text and "https://" not in text.split("__VISER_EMBED_DATA__")[0][-2000:]
    with headless_page(900, 600) as (page, log):
        page.goto(out.as_uri())
        page.wait_for_selector("canvas", timeout=60_000)
        time.sleep(4)
        assert page.evaluate("document.querySelectorAll('canvas').length") >= 1
    assert not log.page_errors, log.page_errors
    assert not log.remote_requests, log.remote_requests
    assert not log.failed_requests, log.failed_requests


def test_live_mode_steps_the_expert():
    from hifvla_ms.viewer import LiveViewer

    live = LiveViewer(
        TASK, seed=0, policy="expert", port=free_port(), image_size=64, cameras=("base",), autostart=False
    )
    try:
        before = live.node_poses()["panda/panda_hand"]
        assert not live.motion_grid("base").any(), "an episode's first frame has no motion"
        drawn = 0
        for _ in range(8):
            live.step()
            # The panel is the camera frame, upscaled, with the arm's motion drawn as arrows.
            frame = live._td.get(("rgb", "base"))[0].numpy()
            panel = live._frame("base")
            assert panel.shape == (256, 256, 3)
            drawn += bool((panel != np.repeat(np.repeat(frame, 4, axis=0), 4, axis=1)).any())
        assert live.steps == 8
        assert np.abs(live.node_poses()["panda/panda_hand"] - before).max() > 1e-3
        assert "step 8" in live.gui_info.content
        assert drawn > 0, "the moving arm must produce arrows in some frames"
    finally:
        live.close()
