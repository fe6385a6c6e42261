import json

import numpy as np
import pytest

from napari_reflao.demo import run_demo
from napari_reflao.network import build_from_spec, save_model, spec_for_preset


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "untrained-network2"
    spec = spec_for_preset("network2")
    save_model(build_from_spec(spec), spec, path)
    return path


def test_demo_runs_end_to_end_through_the_devices(untrained, tmp_path):
    res = run_demo(method="network", seed=1, model=str(untrained), out=tmp_path,
                   z_offsets_um=(-2.0, 2.0))
    assert res.stacks_used == 2 and res.frames_used == 6
    assert 0 < res.strehl_before < 0.5  # the layer at scale 0.25 is a strong aberration
    assert res.rms_before_rad == pytest.approx(1.49, abs=0.02)  # the recipe's RMS x 0.25
    assert np.isfinite(res.strehl_after) and np.isfinite(res.two_photon_gain)
    assert (tmp_path / "demo-mirror.png").stat().st_size > 20_000  # named after the mode
    d = res.to_dict()
    for key in ("strehl_before", "strehl_after", "two_photon_gain", "rms_before_rad",
                "rms_after_rad", "frames_used", "elapsed_s"):
        assert key in d


def test_demo_without_aberration_is_diffraction_limited_before(untrained, tmp_path):
    res = run_demo(method="network", scale=0.0, model=str(untrained), out=None, z_offsets_um=())
    # 1 up to the off-conjugate SLM's edge diffraction (the rig's typical imperfections)
    assert res.strehl_before == pytest.approx(1.0, abs=1e-4)
    assert res.stacks_used == 1


def test_a_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises((ValueError, FileNotFoundError), match="model"):
        run_demo(model=str(tmp_path / "nothing"), out=None)


def test_the_main_job_with_the_shipped_network_corrects_the_excitation_focus(tmp_path):
    # the network alone: mirror under a layer 0.5 mm above it, network2, three stacks
    res = run_demo(method="network", seed=0, out=tmp_path)
    assert res.model == "network2" and res.frames_used == 9
    assert res.strehl_before < 0.2
    assert res.strehl_after > 2.5 * res.strehl_before, res.to_dict()
    assert res.two_photon_gain > 3.0
    assert res.residual_rms_even_rad < 0.5 * res.rms_before_rad  # even modes: what it sees best


def test_the_guide_star_experiment_with_the_shipped_network_corrects_too():
    res = run_demo(seed=0, guide_star=True, out=None, method="network")
    assert res.model == "network3-range" and res.mode == "guide_star"
    assert res.strehl_before < 0.2 and res.strehl_after > 0.4, res.to_dict()
    assert res.rms_after_rad < 0.6 * res.rms_before_rad


def test_the_guide_star_demo_takes_the_hybrid_past_the_network_and_counts_its_frames(capsys):
    from napari_reflao.cli import main

    alone = run_demo(seed=0, guide_star=True, out=None, method="network")
    assert main(["demo", "--guide-star", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["method"] == "hybrid" and d["searched"] == list(range(4, 22))
    assert d["two_photon_after"] > max(0.8, alone.two_photon_after)
    # refined (the default), within the mirror's 45 frames (issue 25)
    assert d["refined"] and d["target_frames"] == 45
    assert d["meets_target"] and d["frames_total"] <= 45
    # the loop's stacks (3 planes x 3 offsets an update) and its checks, then the search
    assert d["frames_used"] % 9 == 0 and d["two_photon_frames"] > 0
    assert d["frames_total"] == d["frames_used"] + d["two_photon_frames"]
    # the network alone: no frame cap (issue 15)
    assert main(["demo", "--guide-star", "--no-refine", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert not d["refined"] and d["target_frames"] is None and d["frames_total"] > 45


@pytest.fixture(scope="module")
def untrained3(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "untrained-network3"
    spec = spec_for_preset("network3")
    save_model(build_from_spec(spec), spec, path)
    return path


def test_each_mode_keeps_its_own_figure_and_says_where_it_went(untrained, untrained3, tmp_path,
                                                                capsys):
    import json

    from napari_reflao.cli import main

    common = ["--z-offsets-um", "--out", str(tmp_path), "--json"]
    assert main(["demo", "--model", str(untrained), *common]) == 0
    mirror = json.loads(capsys.readouterr().out)
    assert mirror["figures"] == [str(tmp_path / "demo-mirror.png")]
    before = (tmp_path / "demo-mirror.png").read_bytes()
    assert main(["demo", "--guide-star", "--model", str(untrained3), *common]) == 0
    guide_star = json.loads(capsys.readouterr().out)
    assert guide_star["figures"] == [str(tmp_path / "demo-guide-star.png")]
    assert (tmp_path / "demo-mirror.png").read_bytes() == before  # not overwritten
    assert main(["demo", "--model", str(untrained), *common[:-1]]) == 0
    assert f"  figure             {tmp_path / 'demo-mirror.png'}" in capsys.readouterr().out


def test_the_demo_reports_its_steps(untrained, tmp_path, capsys, monkeypatch):
    from napari_reflao.cli import _common, main

    steps: list[tuple[int, int]] = []
    run_demo(method="network", seed=1, model=str(untrained), out=None, z_offsets_um=(),
             progress=lambda *a: steps.append(a))
    assert steps == [(1, 4), (2, 4), (3, 4), (4, 4)]  # no figure: four steps
    monkeypatch.setattr(_common, "_on_terminal", lambda: True)
    assert main(["demo", "--model", str(untrained), "--z-offsets-um", "--out",
                 str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "demo: " in err and "/5 [" in err  # a bar on a terminal, on stderr


@pytest.fixture
def saved_figures(monkeypatch):
    """Every matplotlib figure saved during the test, in order."""
    from matplotlib.figure import Figure

    figures: list[Figure] = []
    savefig = Figure.savefig

    def keep(self, *args, **kwargs):
        figures.append(self)
        return savefig(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return figures


def test_the_demo_figure_has_a_colour_bar_and_a_peak_per_image(untrained, tmp_path,
                                                                saved_figures):
    run_demo(method="network", seed=1, model=str(untrained), out=tmp_path, z_offsets_um=())
    (fig,) = saved_figures
    images = [ax for ax in fig.axes if ax.get_images() and ax.get_label() != "<colorbar>"]
    bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
    assert len(images) == 4 and len(bars) == 4
    titles = [ax.get_title() for ax in images]
    assert all("peak " in t for t in titles), titles
    # the two foci each on their own scale, the two bead images on one: the titles say which
    assert [("own scale (not shared)" in t, "scale shared with" in t) for t in titles] == [
        (True, False), (True, False), (False, True), (False, True)]
    focus, beads = images[:2], images[2:]
    assert focus[0].get_images()[0].get_clim() != focus[1].get_images()[0].get_clim()
    assert beads[0].get_images()[0].get_clim() == beads[1].get_images()[0].get_clim()


def test_the_api_runs_what_the_cli_runs_by_default():
    import inspect

    from napari_reflao.cli import build_parser

    default = inspect.signature(run_demo).parameters["method"].default
    assert default == build_parser().parse_args(["demo"]).method == "auto"


def test_auto_is_the_hybrid_where_there_is_a_two_photon_detector():  # in either mode
    from types import SimpleNamespace

    from napari_reflao.demo import choose_method

    with_detector = SimpleNamespace(two_photon="TwoPhoton")
    without = SimpleNamespace(two_photon=None)
    assert choose_method("auto", with_detector, guide_star=False) == "hybrid"
    assert choose_method("auto", with_detector, guide_star=True) == "hybrid"
    assert choose_method("auto", without, guide_star=True) == "network"
    assert choose_method("auto", without, guide_star=False) == "network"
    with pytest.raises(ValueError, match="two-photon detector"):
        choose_method("hybrid", without, guide_star=False)


def test_the_network_alone_on_a_mirror_leaves_the_odd_modes_and_says_which(untrained):
    res = run_demo(seed=1, model=str(untrained), out=None, z_offsets_um=(), method="network")
    assert res.method == "network"
    assert res.left_alone == [2, 3, 7, 8, 9, 10, 16, 17, 18, 19, 20, 21]
    assert res.two_photon_frames == 0 and res.frames_total == res.frames_used == 3


def test_reflao_demo_meets_the_target_with_the_curvature_search_and_says_so(tmp_path, capsys):
    from napari_reflao.cli import main

    assert main(["demo", "--out", str(tmp_path), "--search", "curvature"]) == 0
    out = capsys.readouterr().out
    assert "method             hybrid" in out
    assert "target             two-photon signal >= 0.8 with <= 45 frames: met" in out
    assert main(["demo", "--out", str(tmp_path), "--search", "curvature", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["method"] == "hybrid" and d["meets_target"] and d["search"] == "curvature"
    assert d["two_photon_after"] >= 0.8 and d["frames_total"] <= 45
    assert d["frames_used"] == 6 and d["two_photon_frames"] == d["frames_total"] - 6
    assert d["rig_time_s"] > 0.1 * d["two_photon_frames"]


def test_the_demo_figure_counts_every_frame_the_instrument_took(untrained, tmp_path,
                                                               saved_figures):
    res = run_demo(seed=1, model=str(untrained), out=tmp_path, z_offsets_um=(), method="network")
    (fig,) = saved_figures
    head = fig.get_suptitle()
    assert "network correction" in head
    assert f"{res.frames_used} camera + {res.two_photon_frames} two-photon frames" in head
    assert f"= {res.frames_total}" in head and "s on a rig" in head


def test_reflao_demo_runs_the_default_search_and_says_truly_whether_it_met_the_target(capsys):
    """The default (auto) fits the bead images on the mirror; the verdict is the numbers'."""
    from napari_reflao.cli import main

    assert main(["demo", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["method"] == "hybrid" and d["search"] == "curvature+diversity"
    assert d["frames_total"] <= 45 and d["two_photon_after"] > 5 * d["two_photon_before"]
    assert d["meets_target"] == (d["two_photon_after"] >= 0.8 and d["frames_total"] <= 45)
