"""Volume rendering of ray batches through a field, forward and backward.

    origins, directions --clip to box--> [t_near, t_far]
        --stratified samples, or marching through an occupancy grid-->
        packed intervals --midpoints--> positions
        --field--> (sigma, rgb) --composite--> (color, opacity, depth)
        [--the held-out colour transform (a run with appearance)--> color]

Every stage runs on the device. Without a grid, nothing is read back: the
network runs over the sampler's whole capacity (R * n_samples slots), slots
past the packed total hold zero positions and are never composited. With a
grid, the number of samples varies with the scene, so the renderer reads the
packed total S back once per batch (one int) and runs the network over S
rounded up to a multiple of 16. The copy is enqueued, without waiting, as
the batch is marched (:meth:`Renderer.march`); a trainer marches each
step's rays during the step before, so the total it waits for was made
before the work it leaves queued, and the device never runs dry. A
training batch may be cut behind its rays' opaque fronts first
(:meth:`Renderer.cut_behind`: a density pass over the marched samples in
rounds of the rays still open, then the network over the samples in front
of the fronts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..data.lens import PINHOLE
from ..runtime import PendingRead
from ..stages.appearance import Appearance, held_out_transform
from ..stages.blocked import BLOCK, n_blocks
from ..stages.composite import Composite, distortion_defines
from ..stages.rays import Rays
from ..stages.sampling import CutRounds, PackedSamples, Sampler


GROW_AT = 0.75  # a marched batch filling more of its sample slots doubles the next ones
# A cut's density pass (Renderer.cut_behind): rounds of the next 16 samples of the rays
# still open, three before one of all the rest (lego 800x800 after 1000 steps: 0.55 of the
# marched samples evaluated instead of all, the kept ones 0.41; README, "The density pass
# in rounds")
CUT_ROUNDS, CUT_ROUND_SAMPLES = 3, 16


@dataclass(frozen=True)
class SceneBounds:
    """Where the scene is: a box in world units and a ray parameter range.

    A bounded scene lies in the box; rays are clipped to it. With
    ``contraction`` the box is the foreground of a scene that goes on to
    infinity: rays span [near, far] and the field sees contracted
    coordinates (``kernels/sampling.cl``, field_coordinates), marched with
    steps uniform in contracted space beyond the box. ``crop``, a box in
    world units (an export's, clnerf.outputs), cuts the rays to it instead.
    """

    aabb: tuple  # (xmin, ymin, zmin, xmax, ymax, zmax)
    near: float
    far: float
    contraction: bool = False  # the L-inf scene contraction beyond the box
    crop: tuple | None = None  # (xmin, ..., zmax): rays are clipped to this box instead

    @property
    def clip_box(self) -> tuple:
        """The box rays are clipped to: ``crop``, else the scene box, or all of space."""
        if self.crop is not None:
            return self.crop
        return self.aabb if not self.contraction else (-np.inf,) * 3 + (np.inf,) * 3


class Renderer:
    """Renders ray batches through ``field``.

    Without ``grid``: ``n_samples`` stratified samples per ray. With an
    :class:`clnerf.stages.occupancy.OccupancyGrid`: samples every ``grid.step_size``
    in the grid's occupied cells (:meth:`Sampler.march`), at most
    ``max_samples`` per ray; the sample buffers start at ``n_samples`` slots
    per ray and double whenever a batch fills them (that batch is marched
    again), so no batch loses samples to the capacity, or fills more than
    GROW_AT of them (for the batches after it).

    ``transmittance_stop`` (e.g. 1e-4) builds the compositing with early ray
    termination (see :mod:`clnerf.stages.composite` for its error bound); None
    composites every sample. ``distortion`` > 0 adds that weight of the
    distortion loss to the backward (:func:`clnerf.stages.composite.
    distortion_defines`), over the scene's ray range, in disparity for an
    unbounded scene.

    :meth:`set_held_out_transform` makes a view renderer apply the mean
    colour transform of a run's training images to every ray's colour after
    compositing (forward only: training applies each image's own transform
    itself, :class:`clnerf.run.step.Trainer`).

    Buffers are sized on the first batch and reused while the batch size
    stays the same (a training loop allocates nothing per step).
    """

    def __init__(self, rt, dtype, field, bounds: SceneBounds, n_samples: int, grid=None,
                 max_samples: int = 1024, transmittance_stop: float | None = None,
                 distortion: float = 0.0):
        self.rt, self.field, self.bounds, self.n_samples = rt, field, bounds, n_samples
        self.grid, self.max_samples = grid, max_samples
        self.rays = Rays(rt, dtype)
        self.sampler = Sampler(rt, dtype, contraction=bounds.contraction)
        # trained by a colour loss only: the backward needs no opacity or depth terms
        defines = {"COLOUR_LOSS_ONLY": True}
        if transmittance_stop:
            defines["TRANSMITTANCE_STOP"] = transmittance_stop
        if distortion:
            defines.update(distortion_defines(distortion, bounds.near, bounds.far,
                                              bounds.contraction))
        self.composite = Composite(rt, dtype, **defines)
        self.dtype = self.composite.dtype
        self.n_evaluated = 0  # samples the field ran over in the last forward
        self.samples_rendered = 0  # ... and in all forwards so far
        self._held_out = None  # real [1, 12], the held-out colour transform, or None
        self._slots = [None, None]  # the BatchBuffers of each march slot
        self._slots_per_ray = float(n_samples)  # sample slots per ray of the next march
        self._points = None  # the field's inputs (see _network_buffers)
        self._kept = None  # the kept count of the last forward's batch, if it was cut

    def set_held_out_transform(self, transforms):
        """Render with the mean of the colour transforms of the training
        images, ``transforms`` (real [N, 12], host:
        :func:`clnerf.stages.appearance.held_out_transform`)."""
        mean = held_out_transform(np.asarray(transforms, self.dtype))
        if self._held_out is None:
            self.appearance = Appearance(self.rt, self.dtype)
            self._held_out = self.rt.to_device(mean)
            self._slots = [None, None]  # the next march allocates the transform's buffers
        else:
            self._held_out.set(mean)

    def march(self, origins, directions, seed: int = 0, step: int = 0, jitter: bool = False,
              slot: int = 0) -> "RayBatch":
        """Clip and sample R rays into the buffers of ``slot`` (0 or 1); with
        a grid, the packed total S then starts on its way to the host
        (:meth:`Runtime.read_later`). Returns at once: :meth:`render` renders
        the batch. A trainer marches the next step's rays into the other
        slot while the current step's are rendered, so the total it waits
        for was made before the work it leaves queued.

        origins, directions: real [R, 3] (unit directions, world units);
        seed, step: key of the sample jitter (training); jitter False
        samples the midpoints of n_samples equal strata, or marches from
        t_near with a grid.
        """
        n_rays = origins.shape[0]
        buffers = self._slots[slot]
        capacity = n_rays * self.n_samples
        if self.grid is not None:
            capacity = min(n_rays * self.max_samples, math.ceil(n_rays * self._slots_per_ray))
        if buffers is None or buffers.n_rays != n_rays:
            buffers = self._slots[slot] = BatchBuffers(
                self.rt, self.dtype, n_rays, capacity, self._held_out is not None)
        elif buffers.capacity < capacity:
            buffers.grow(capacity)
        b = self.bounds
        self.rays.clip_to_box(origins, directions, b.clip_box, b.near, b.far, out=buffers.bounds)
        batch = RayBatch(origins, directions, seed, step, jitter, buffers)
        if self.grid is None:
            self.sampler.stratified(*buffers.bounds, self.n_samples, seed, step, jitter,
                                    out=buffers.samples)
        else:
            self._march(batch)
        return batch

    def _march(self, batch: "RayBatch"):
        s = batch.buffers
        self.sampler.march(batch.origins, batch.directions, *s.bounds, self.grid,
                           self.grid.step_size, self.max_samples, batch.seed, batch.step,
                           batch.jitter, out=s.samples)
        batch.total = self.rt.read_later(s.samples.total)

    def evaluated_slots(self, batch: "RayBatch") -> int:
        """The slots the network runs over for ``batch``: the whole capacity
        R * n_samples (stratified: nothing is read), or the marched total S
        rounded up to a multiple of 16 (waits for the copy :meth:`march`
        enqueued). A batch that filled its buffers doubles them and is
        marched again (that waits for the queue); one that fills more than
        GROW_AT of them doubles the room of the batches marched after it,
        so that a growing scene seldom makes a batch wait for that."""
        s = batch.buffers
        if batch.total is None:
            return s.capacity
        most = s.n_rays * self.max_samples  # no batch needs more
        while batch.slots is None:
            total = int(batch.total.result()[0])
            if total > GROW_AT * s.capacity:  # the batches to come get twice the room
                self._slots_per_ray = max(self._slots_per_ray, 2 * s.capacity / s.n_rays)
            if total < s.capacity or s.capacity >= most:
                batch.slots = min(s.capacity, max(BLOCK, -(-total // BLOCK) * BLOCK))
                batch.marched_samples = min(total, s.capacity)
            else:
                s.grow(min(2 * s.capacity, most))
                self._march(batch)
        return batch.slots

    def forward(self, origins, directions, background, seed: int = 0, step: int = 0,
                jitter: bool = False):
        """Colour, opacity and depth of R rays: :meth:`march`, then :meth:`render`.

        Args:
            origins, directions: real [R, 3] (unit directions, world units).
            background: real [3] or [R, 3].
            seed, step, jitter: as for :meth:`march`.
        Returns:
            (color real [R, 3], opacity real [R], depth real [R]), owned by
            the renderer (overwritten by the next forward); the colour with
            the held-out transform applied, when the renderer has one.
        """
        return self.render(self.march(origins, directions, seed, step, jitter), background)

    def cut_behind(self, batch: "RayBatch", transmittance: float, slots: int,
                   rounds: int = CUT_ROUNDS, round_samples: int = CUT_ROUND_SAMPLES):
        """Leave the samples behind its rays' opaque fronts out of a marched
        batch (training): :meth:`Sampler.cut` keeps each ray's samples in
        front of the point where its transmittance falls below
        ``transmittance``, from the field's density alone, evaluated in
        ``rounds`` rounds of the next ``round_samples`` samples of each ray
        still open and one of the rest (:class:`CutRounds`; the same cut for
        any rounds, most samples behind the fronts never evaluated), in at
        most ``slots`` slots (rounded up to a multiple of 16, at most the
        marched slots, :meth:`evaluated_slots`; a ray that would pass them
        keeps its nearest samples below, later rays none). The batch then
        renders those (:meth:`render` runs the network over the slots); the
        number kept, uncapped, starts on its way to the host (``batch.kept``,
        a PendingRead of int32 [1]), after the sizes of the density pass's
        rounds (``batch.evaluated``, a PendingRead of CutRounds.counts: their
        sum is the number evaluated)."""
        marched = self.evaluated_slots(batch)
        s = batch.buffers
        slots = min(marched, max(BLOCK, -(-slots // BLOCK) * BLOCK))
        state = s.cut_rounds(rounds, round_samples)
        batch.samples = self.sampler.cut(
            s.samples.first(marched), batch.origins, batch.directions, self.bounds.aabb,
            self.field.density, transmittance, state, s.cut_samples(slots), s.kept_total)
        batch.marched, batch.slots = marched, slots
        batch.evaluated = self.rt.read_later(state.counts)
        batch.kept = self.rt.read_later(s.kept_total)

    def _positions(self, samples: PackedSamples, batch: "RayBatch"):
        """The field's inputs for ``samples`` of ``batch`` (their capacity n
        slots): positions and directions real [ceil(n / 16), 3, 16]."""
        capacity = batch.buffers.capacity
        if self._points is None or self._points[0].shape[0] < n_blocks(capacity):
            self._network_buffers(capacity)
        blocks = n_blocks(samples.t_starts.shape[0])
        return self.sampler.points(samples, batch.origins, batch.directions, self.bounds.aabb,
                                   out=(self._points[0][:blocks], self._points[1][:blocks]))

    def render(self, batch: "RayBatch", background):
        """Colour, opacity and depth of a marched batch (see :meth:`forward`;
        of the samples :meth:`cut_behind` kept, if it cut the batch):
        midpoints, field, compositing over :meth:`evaluated_slots` slots."""
        n = self.evaluated_slots(batch)
        s = batch.buffers
        samples = (s.samples if batch.samples is None else batch.samples).first(n)
        positions, sample_directions = self._positions(samples, batch)
        # a cut batch's samples are some of those its density pass evaluated
        kept = None if batch.samples is None else (samples.sources, samples.total)
        sigma, rgb = self.field.forward(positions, sample_directions, n, kept=kept)
        self.n_evaluated, self._kept = n, batch.kept
        self.samples_rendered += n
        self._rendered = s
        self._saved = (sigma, rgb, samples.t_starts, samples.t_ends, samples.packed_info,
                       background)
        color, opacity, depth = self.composite.forward(*self._saved, out=s.outputs)
        if self._held_out is not None:
            color = self.appearance.forward(self._held_out, color, s.held_out_rows,
                                            out=s.shown)
        return color, opacity, depth

    def _network_buffers(self, capacity: int):
        """The field's inputs and output gradients for C = capacity slots."""
        empty = self.rt.empty
        # positions, directions: real [NB, 3, 16], NB = ceil(C / 16)
        points = (n_blocks(capacity), 3, BLOCK)
        self._points = (empty(points, self.dtype), empty(points, self.dtype))
        # dsigma: real [C]; drgb: real [C, 3]
        self._dsigma, self._drgb = empty(capacity, self.dtype), empty((capacity, 3), self.dtype)

    def stage_outputs(self) -> list:
        """(name, buffer) of what the last forward made, in the order it made
        them: sample positions, field density and colour, rendered colour
        (of a cut batch, its kept samples: the network pass left the padding
        slots after them untouched; waits for their count)."""
        n = self.n_evaluated
        if self._kept is not None:
            n = min(n, int(self._kept.result()[0]))
        sigma, rgb = self._saved[:2]
        return [("sample positions (sampling)", self._points[0][:n_blocks(n)]),
                ("field density sigma", sigma[:n]), ("field colour rgb", rgb[:n]),
                ("rendered colour (compositing)", self._rendered.outputs[0])]

    def backward(self, dcolor):
        """Field parameter gradients from dcolor real [R, 3] of the last forward."""
        n = self.n_evaluated
        dsigma, drgb = self._dsigma[:n], self._drgb[:n]
        # Slots no ray covers receive no gradient from compositing: clear them.
        self.rt.clear(dsigma)
        self.rt.clear(drgb)
        no_grad = self._rendered.no_grad
        self.composite.backward(*self._saved, dcolor, no_grad, no_grad,
                                out=(dsigma, drgb))
        self.field.backward(dsigma, drgb, n)


class BatchBuffers:
    """The device buffers of one ray batch: per ray, its ray range, outputs
    and unused output gradients; per sample slot, its packed samples."""

    def __init__(self, rt, dtype, n_rays: int, capacity: int, held_out: bool):
        self.rt, self.dtype, self.n_rays = rt, dtype, n_rays
        # t_near, t_far: real [R]; color real [R, 3], opacity, depth real [R]
        self.bounds = (rt.empty(n_rays, dtype), rt.empty(n_rays, dtype))
        self.outputs = (rt.empty((n_rays, 3), dtype), rt.empty(n_rays, dtype),
                        rt.empty(n_rays, dtype))
        self.no_grad = rt.zeros(n_rays, dtype)  # real [R]
        if held_out:
            # the held-out transform's row for every ray: int32 [R] zeros;
            # the transformed colours: real [R, 3]
            self.held_out_rows = rt.zeros(n_rays, np.int32)
            self.shown = rt.empty((n_rays, 3), dtype)
        self.grow(capacity)

    def grow(self, capacity: int):
        """Sample buffers of C = capacity slots (the old samples are dropped)."""
        self.samples = PackedSamples.empty(self.rt, self.n_rays, capacity, self.dtype)
        self.capacity = capacity
        self._cut = self._rounds = None
        self.kept_total = self.rt.empty(1, np.int32)  # int32 [1]: K of the last cut

    def cut_samples(self, slots: int) -> PackedSamples:
        """The packed samples a cut of this batch keeps, ``slots`` of them
        (<= the capacity), in buffers kept for the next cuts."""
        if self._cut is None:
            self._cut = PackedSamples.empty(self.rt, self.n_rays, self.capacity, self.dtype,
                                            sources=True)
        return self._cut.first(slots)

    def cut_rounds(self, n_rounds: int, round_samples: int) -> CutRounds:
        """The state of a cut of this batch in those rounds, kept for the next cuts."""
        r = self._rounds
        if r is None or (r.n_rounds, r.round_samples) != (n_rounds, round_samples):
            self._rounds = CutRounds.empty(self.rt, self.n_rays, self.capacity, self.dtype,
                                           n_rounds, round_samples)
        return self._rounds


@dataclass
class RayBatch:
    """Rays marched by :meth:`Renderer.march`, waiting for :meth:`Renderer.render`."""

    origins: object  # real [R, 3]
    directions: object  # real [R, 3]
    seed: int
    step: int
    jitter: bool
    buffers: BatchBuffers
    total: PendingRead | None = None  # the marched total on its way (with a grid)
    slots: int | None = None  # what evaluated_slots made of it
    marched_samples: int | None = None  # of those slots, the ones holding samples
    samples: PackedSamples | None = None  # what cut_behind kept (None: the marched ones)
    marched: int | None = None  # the marched slots, once cut_behind cut them to `slots`
    kept: PendingRead | None = None  # the number cut_behind kept, on its way
    evaluated: PendingRead | None = None  # ... and its density pass's round sizes (CutRounds.counts)


def balanced_chunk(n: int, chunk: int) -> int:
    """The batch size for rendering n rays in batches of at most about
    ``chunk``: the fewest batches, of equal size rounded up to a multiple of
    BLOCK (a view of 10k rays in two batches of 5008, not 8192 + a padded
    8192). Every view of one size gets the same batch size, so the buffers
    are reused."""
    batches = -(-n // chunk)
    per_batch = -(-n // batches)
    return -(-per_batch // BLOCK) * BLOCK


def render_ray_batches(renderer: Renderer, origins, directions, background,
                       chunk: int = 8192):
    """Render R rays given on the host batch by batch: yields (start, stop,
    color real [m, 3], opacity real [m], depth real [m]) host arrays of rays
    start .. stop (m = stop - start) in order (see
    :class:`clnerf.stages.composite.Composite`); a caller may pause between
    batches (each batch's work is finished and read back when it is yielded).

    origins, directions: real [R, 3] (unit directions); background: real [3].
    Rays go in batches of :func:`balanced_chunk` (the last one padded with
    repeated rays; each ray's result does not depend on its batch).
    """
    rt, dtype = renderer.rt, renderer.dtype
    origins, directions = np.asarray(origins, dtype), np.asarray(directions, dtype)
    bg = rt.to_device(np.asarray(background, dtype))
    n = origins.shape[0]
    batch = balanced_chunk(n, chunk)
    for start in range(0, n, batch):
        stop = min(n, start + batch)
        rays = np.arange(start, start + batch) % n  # fixed batch size
        c, a, z = renderer.forward(rt.to_device(origins[rays]), rt.to_device(directions[rays]),
                                   bg)
        m = stop - start
        yield start, stop, c.get()[:m], a.get()[:m], z.get()[:m]


def render_rays(renderer: Renderer, origins, directions, background, chunk: int = 8192) -> dict:
    """Render R rays given on the host (:func:`render_ray_batches`); returns
    host arrays color [R, 3], opacity [R] and depth [R]."""
    n = len(origins)
    color = np.empty((n, 3), renderer.dtype)
    opacity = np.empty(n, renderer.dtype)
    depth = np.empty(n, renderer.dtype)
    for start, stop, c, a, z in render_ray_batches(renderer, origins, directions, background,
                                                   chunk):
        color[start:stop], opacity[start:stop], depth[start:stop] = c, a, z
    return {"color": color, "opacity": opacity, "depth": depth}


def pixel_rays(renderer: Renderer, cam_to_world, intrinsics, height: int, width: int,
               lens: str = PINHOLE, distortion=None):
    """Origins and unit directions, host arrays real [H * W, 3], of the rays
    through every pixel of a view, row by row (:meth:`Rays.from_pixels`).

    cam_to_world: real [4, 4]; intrinsics: (fx, fy, cx, cy); lens,
    distortion: the view's lens model and its coefficients [C]
    (:mod:`clnerf.data.lens`; none for a pinhole).
    """
    rt, dtype = renderer.rt, renderer.dtype
    n = height * width
    camera_rays = renderer.rays if lens == PINHOLE else Rays(rt, dtype, lens=lens)
    # distortion: real [1, C], or None for a pinhole
    lens_coefficients = None if lens == PINHOLE else rt.to_device(
        np.asarray(distortion, dtype)[None])
    origins, directions = camera_rays.from_pixels(
        rt.to_device(np.zeros(n, np.int32)), rt.to_device(np.arange(n, dtype=np.int32)),
        rt.to_device(np.asarray(cam_to_world, dtype)[None]),
        rt.to_device(np.asarray(intrinsics, dtype)[None]), width,
        distortion=lens_coefficients)
    return origins.get(), directions.get()


def render_image(renderer: Renderer, cam_to_world, intrinsics, height: int, width: int,
                 background, chunk: int = 8192, lens: str = PINHOLE, distortion=None) -> dict:
    """Render one view; returns host arrays color [H, W, 3], opacity and
    depth [H, W] and the unit ray directions [H, W, 3] (world frame).

    cam_to_world: real [4, 4]; intrinsics: (fx, fy, cx, cy); background: real [3];
    lens, distortion: as for :func:`pixel_rays`.
    """
    origins, directions = pixel_rays(renderer, cam_to_world, intrinsics, height, width,
                                     lens, distortion)
    image = render_rays(renderer, origins, directions, background, chunk)
    return {"color": image["color"].reshape(height, width, 3),
            "opacity": image["opacity"].reshape(height, width),
            "depth": image["depth"].reshape(height, width),
            "directions": directions.reshape(height, width, 3)}
