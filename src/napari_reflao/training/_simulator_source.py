"""An endless source: samples rendered on the fly by the direct simulator (no dataset store).

Sample ``i`` of the stream is a pure function of ``(seed, i)``, so any process can render any
part of it, and a resumed run continues the same stream.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch

from napari_reflao._util import check_int, from_plain, to_plain
from napari_reflao.datasets import DATASET_KINDS, Draw, draw_modulations, draw_spectra

if TYPE_CHECKING:
    from collections.abc import Iterator, Mapping

    from napari_reflao.optics import CameraModel, Imperfections, OpticalParams, Sample
    from napari_reflao.training._sources import Batch


class SimulatorSource:
    """Samples drawn on the fly from the direct simulator (no dataset store).

    Parameters
    ----------
    kind
        Dataset kind (``"independent"``, ``"coupled"``, ``"detection"``).
    n_modes
        ``J``, Zernike modes per path.
    scale
        Recipe scale factor (see :func:`~napari_reflao.datasets.recipe_coefficients`); the
        literal recipe (``1``) needs a fine pupil grid.
    params, imperfections, sample, camera
        The simulated microscope (defaults: the paper's optics, typical imperfections, a mirror
        at focus, a noisy auto-exposed camera).
    coupling
        Relative exc/det variation of ``"coupled"`` data (0.3: the paper's +/-30 %).
    draw
        How each sample's strength (RMS, radians) and spectrum are drawn
        (:class:`~napari_reflao.datasets.Draw`); ``None``: the recipe at ``scale``.
    seed
        Stream seed: sample ``i`` depends only on ``(seed, i)``.
    val_size
        Samples ``0 .. val_size - 1`` form the validation set (rendered once).
    render_batch
        Samples per call to the forward model (memory bound).

    Notes
    -----
    Process ``r`` of ``W`` at global step ``g`` with per-process batch ``B`` trains on samples
    ``val_size + (g W + r) B .. + B - 1``; the camera noise of that batch is seeded by
    ``(seed, first sample index)``.
    """

    def __init__(
        self,
        kind: str,
        n_modes: int = 28,
        *,
        scale: float = 0.25,
        params: OpticalParams | None = None,
        imperfections: Imperfections | None = None,
        sample: Sample | None = None,
        camera: CameraModel | None = None,
        coupling: float = 0.3,
        draw: Draw | None = None,
        seed: int = 0,
        val_size: int = 1024,
        render_batch: int = 64,
    ) -> None:
        from napari_reflao.optics import CameraModel, Imperfections, OpticalParams, Sample

        if kind not in DATASET_KINDS:
            raise ValueError(f"unknown dataset kind {kind!r}; allowed: {', '.join(DATASET_KINDS)}")
        self.kind = kind
        self.n_modes = check_int(n_modes, "n_modes", 2)
        self.scale = float(scale)
        self.coupling = float(coupling)
        self.draw = draw if draw is not None else Draw()
        self.seed = check_int(seed, "seed", 0)
        self.val_size = check_int(val_size, "val_size", 1)
        self.render_batch = check_int(render_batch, "render_batch", 1)
        self.params = params if params is not None else OpticalParams()
        self.imperfections = imperfections if imperfections is not None else Imperfections.typical()
        self.sample = sample if sample is not None else Sample()
        self.camera = camera if camera is not None else CameraModel()
        self.input_shape = (
            self.params.n_planes, self.params.camera_size_px, self.params.camera_size_px
        )
        draw_modulations(kind, self.seed, 0, 0, self.n_modes, self.scale, self.coupling,
                         self.draw)  # checks
        self._model: Any = None
        self._val: list[Batch] | None = None
        self.device = torch.device("cpu")
        self.rank, self.world_size = 0, 1

    @classmethod
    def from_optical_params(
        cls, optical_params: Mapping[str, Any], kind: str, n_modes: int, **kwargs: Any
    ) -> SimulatorSource:
        """A source rendering with the optics recorded in a model or dataset.

        Parameters
        ----------
        optical_params
            ``{"optics": {"params": ..., "imperfections": ...}, "camera": ..., "sample": ...,
            "scale": ..., "coupling": ..., "draw": ...}`` as in :attr:`ModelSpec.optical_params`
            (from a store's attributes or a :class:`SimulatorSource`); missing parts take
            defaults (no ``"draw"``: the recipe).
        kind, n_modes
            Dataset kind and modes per path.
        **kwargs
            Other constructor arguments (``seed``, ``val_size``...); they override the recorded
            ``scale``, ``coupling`` and ``draw``.
        """
        from napari_reflao.optics import Sample
        from napari_reflao.optics.parameters import optics_from_plain

        d = dict(optical_params)
        built: dict[str, Any] = optics_from_plain(d)
        if d.get("sample"):
            sample = from_plain(dict(d["sample"]))
            sample["guide_star_um"] = tuple(sample.get("guide_star_um", (0.0, 0.0)))
            built["sample"] = Sample(**sample)
        for k in ("scale", "coupling"):
            if d.get(k) is not None:
                built[k] = float(d[k])
        if d.get("draw") is not None:
            built["draw"] = Draw.from_plain(d["draw"])
        built.update(kwargs)
        return cls(kind, n_modes, **built)

    def describe(self) -> dict[str, Any]:
        """Everything that defines the stream (plain JSON)."""
        return {
            "source": "simulator", "kind": self.kind, "n_modes": self.n_modes,
            "seed": self.seed, "val_size": self.val_size, "input_shape": list(self.input_shape),
            **self.optical_params(),
        }

    def optical_params(self) -> dict[str, Any]:
        """Optics, camera, sample and recipe of the stream, as plain data.

        The keys are those a dataset store records: ``optics`` (``params``, ``imperfections``),
        ``camera``, ``sample``, ``scale``, ``coupling``, and ``draw``
        (:meth:`Draw.to_plain <napari_reflao.datasets.Draw.to_plain>`) for a range draw only,
        so that a recipe stream describes itself as it always did (and its runs resume).
        """
        out: dict[str, Any] = {
            "optics": {
                "params": to_plain(self.params),
                # as a store records it (ForwardModel.describe): unset rig fields left out
                "imperfections": to_plain(self.imperfections.to_plain()),
            },
            "camera": to_plain(self.camera),
            "sample": to_plain(self.sample),
            "scale": self.scale,
            "coupling": self.coupling,
        }
        if not self.draw.is_recipe:
            out["draw"] = self.draw.to_plain()
        return out

    def check_sampling(self, count: int) -> None:
        """Refuse a stream whose first ``count`` samples the pupil grid cannot all sample.

        A range draw mixes strengths; the strongest need a finer grid than the others, and the
        forward model would only refuse one when it renders it, hours into a run. This checks
        samples ``0 .. count - 1`` (the validation set and the training samples of a planned
        run) before training starts, and names the grid that samples them all.

        Raises
        ------
        napari_reflao.optics.PhaseStepError
            Some sample's SLM phase changes by pi or more between neighbouring pupil pixels.
        """
        from napari_reflao.datasets._sampling import check_pupil_sampling

        check_int(count, "count", 0)
        for lo in range(0, count, 65536):  # a bounded amount of memory at a time
            n = min(65536, count - lo)
            coeffs = draw_modulations(self.kind, self.seed, lo, n, self.n_modes, self.scale,
                                      self.coupling, self.draw)
            check_pupil_sampling(coeffs, self.params, self.imperfections,
                                 what="samples of the stream", start=lo)

    def spectra(self, start: int, count: int) -> Any:
        """Spectrum names of samples ``start .. start + count - 1``, ``(count, 2)`` (exc, det).

        See :func:`~napari_reflao.datasets.draw_spectra`; what stratified evaluation groups by.
        """
        return draw_spectra(self.kind, self.seed, start, count, self.n_modes, self.scale,
                            self.coupling, self.draw)

    def setup(self, device: torch.device, rank: int, world_size: int) -> None:
        """Build the torch forward model on ``device``."""
        from napari_reflao.optics import ForwardModel

        self.device = torch.device(device)
        self.rank, self.world_size = rank, world_size
        self._model = ForwardModel(
            self.params, self.imperfections, self.n_modes, backend="torch", device=self.device
        )
        self._val = None

    def train_steps(self, batch_size: int) -> int | None:
        """``None``: the stream is endless."""
        return None

    def render(self, start: int, count: int) -> Batch:
        """Samples ``start .. start + count - 1`` of the stream: (uint8 tensor, float32 tensor)."""
        if self._model is None:
            self.setup(self.device, self.rank, self.world_size)
        images, coeffs = [], []
        for s in range(start, start + count, self.render_batch):
            n = min(self.render_batch, start + count - s)
            c = draw_modulations(
                self.kind, self.seed, s, n, self.n_modes, self.scale, self.coupling, self.draw
            )
            stacks = self._model.stacks(
                c[:, 0], c[:, 1], self.sample, self.camera, rng=[self.seed, s]
            )
            images.append(stacks)
            coeffs.append(torch.as_tensor(c, dtype=torch.float32, device=self.device))
        return torch.cat(images), torch.cat(coeffs)

    def train_batches(
        self, epoch: int, first_step: int, n_steps: int, global_step: int, batch_size: int
    ) -> Iterator[Batch]:
        """Batches of global steps ``global_step .. global_step + n_steps - 1`` of this rank."""
        for g in range(global_step, global_step + n_steps):
            start = self.val_size + (g * self.world_size + self.rank) * batch_size
            yield self.render(start, batch_size)

    def val_batches(self, batch_size: int) -> Iterator[Batch]:
        """The share of samples ``0 .. val_size - 1`` of this rank (rendered once)."""
        if self._val is None:
            per = math.ceil(self.val_size / self.world_size)
            lo = min(self.rank * per, self.val_size)
            hi = min(lo + per, self.val_size)
            self._val = [self.render(s, min(batch_size, hi - s)) for s in range(lo, hi, batch_size)]
        return iter(self._val)
