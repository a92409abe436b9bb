"""Run-time hooks on an unmodified DROID-SLAM checkout that capture its last global BA step.

What DROID does at the end of a run (``Droid.terminate``, 2022 and 2025 code alike): two
backend calls, ``backend(7)`` then ``backend(12)``; each builds a fresh ``FactorGraph`` and
calls ``graph.update_lowmem(steps=...)``, whose every step runs the update operator over the
edges in chunks of 8 source frames (each call returning ``net, delta, weight, damping,
upmask``) and then one ``video.ba(target, weight, eta, ii, jj, t0, t1, ...)``. After the call
the graph is cleared, so nothing of it survives ``terminate()``: the hooks must record it
while it runs.

:class:`DroidHooks` wraps ``FactorGraph.update_lowmem`` at the class level. For the duration
of each call it also wraps that graph's ``update_op`` and its video's ``ba`` (instance
attributes, restored afterwards). In the *last* step of each call (``steps`` is read from the
call's arguments) it records

* every update-operator chunk's ``upmask`` ([1, K, 576, h, w], K = number of distinct source
  frames ``unique(ii)`` of the chunk, in ascending order) per source keyframe;
* the arguments of the BA call (``target``/``weight`` [E, 2, h, w], ``eta``, ``ii``, ``jj``,
  ``t0``, ``t1``, ``itrs``, ``lm``, ``ep``), the graph's raw ``damping`` and the video's
  ``poses``, ``disps``, ``intrinsics``, ``tstamp`` **before** the BA call (the BA's starting
  point, which is what the export contract wants) and ``poses``/``disps`` after it (a
  reference for validating an offline BA);
* optionally ``video.disps_up``. With DROID's ``--upsample``, ``update_lowmem`` calls
  ``video.upsample(unique(iis), upmask)`` inside the chunk loop, i.e. *before* the BA call, so
  ``disps_up`` is the convex upsampling of the disparities **before** the captured BA (the
  export's ``disps``) with the captured ``upmask``; it lags ``poses``/``disps`` after the BA by
  the BA's 2 Gauss-Newton iterations. It is read before the BA call accordingly.

Each ``update_lowmem`` call supersedes the previous capture, so after ``terminate()`` the
capture is the last step of the last global BA. The superseded capture is released as soon as
the newer call begins recording (its last step's first update-operator chunk), so the host
never holds two upmasks of N keyframes at once (``backend(7)``'s and ``backend(12)``'s); the
upmask chunks are written straight into one ``[N, 576, h, w]`` array (:class:`UpmaskStore`).

It also wraps ``FactorGraph.rm_keyframe``. The 2022 code (``8016d2b``) copies slot ``ix + 1``
into slot ``ix`` of the images, poses, disparities, intrinsics and features, but not of
``video.tstamp`` (issue princeton-vl/DROID-SLAM#129), so keyframe ``ix`` would keep the stream
index of the dropped frame. The 2022 frontend only calls it with ``ix = t - 2`` (the
next-to-last keyframe), where only slot ``t - 1`` lies above ``ix``, so the one-slot copy is
the same as moving the tail down. When the wrapped call leaves ``tstamp[ix]`` unchanged, the
hook moves ``tstamp[ix + 1:t]`` down one slot (for ``ix = t - 2``: the same one-slot copy). This
corrects DROID's own buffer, so DROID's trajectory filler, and with it the trajectory that
``terminate()`` returns, then uses the corrected stamps too: on 2022 code the hooked run's
trajectory differs from an unhooked one (the count is :attr:`DroidHooks.tstamp_fixes`). The
2025 code moves ``tstamp`` itself; the hook then does nothing.

Every DROID name the exporter touches is listed in :data:`DROID_API`; a missing one fails
with :class:`DroidVersionError` naming it.

The hooks accept NumPy arrays as well as torch tensors (all conversion goes through
:func:`droid_export.arrays.to_numpy`), so they run on stand-in objects in the tests.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import MutableMapping
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Tuple

import numpy as np

from .arrays import counter_value, scalar, to_numpy

#: Every DROID-SLAM name the exporter relies on, in one place.
DROID_API: Dict[str, tuple] = {
    # Importable module (with DROID's droid_slam/ folder on sys.path) and class.
    "module": ("factor_graph", "FactorGraph"),
    # FactorGraph methods wrapped at the class level.
    "graph_methods": ("update_lowmem",),
    "graph_methods_optional": ("rm_keyframe",),
    # FactorGraph instance attributes read during update_lowmem.
    "graph_attrs": ("video", "update_op", "damping"),
    # DepthVideo attributes read when the BA is called. poses [buf,7] T_cw [t, q xyzw];
    # disps [buf,h,w] inverse depth at 1/8 resolution; intrinsics [buf,4] = full-res / 8;
    # tstamp [buf] stream index; counter = number of keyframes (mp.Value or int).
    "video_attrs": ("poses", "disps", "intrinsics", "tstamp", "counter", "ba"),
    # Optional DepthVideo attributes: sensor inverse depth (must be all zero: monocular),
    # stereo flag (must be False), full image size, convex-upsampled disparities.
    "video_attrs_optional": ("disps_sens", "stereo", "ht", "wd", "disps_up"),
    # Parameters of DepthVideo.ba in DROID's positional order.
    "ba_params": ("target", "weight", "eta", "ii", "jj", "t0", "t1", "itrs", "lm", "ep",
                  "motion_only"),
    # Parameters of the update operator (UpdateModule.forward) in positional order; the
    # source frames are "ii". Its output is (net, delta, weight, damping, upmask).
    "update_op_params": ("net", "inp", "corr", "flow", "ii", "jj"),
    "update_op_outputs": 5,
    "upmask_channels": 576,
    # Parameter of FactorGraph.update_lowmem giving the number of steps.
    "steps_param": "steps",
}

UPMASK_CHANNELS = DROID_API["upmask_channels"]


class UpmaskStore(MutableMapping):
    """Keyframe → ``[576, h, w]`` upmask logits, held in one dense ``[rows, 576, h, w]`` array.

    Behaves like the ``dict`` it replaces (``store[k]``, ``del store[k]``, ``sorted(store)``,
    ``items()``), but each mask is copied into its row of one preallocated array as it
    arrives, so the assembled ``[N, 576, h, w]`` tensor the export writes is a view of that
    array (:meth:`dense_view`) instead of one more copy of all masks. Rows without a mask are
    zeros. The first mask fixes the row shape; the array grows when a keyframe beyond its rows
    arrives and is widened when a mask of a wider dtype arrives (values unchanged). A mask of
    another shape is kept aside as it is (the writer then refuses it by name).
    """

    def __init__(self, rows: int = 0, dense: Optional[np.ndarray] = None, present=()):
        self._rows = max(int(rows), 0)
        self._dense = dense
        self._present = {int(k) for k in present}
        self._extra: Dict[int, np.ndarray] = {}

    @property
    def dense(self) -> Optional[np.ndarray]:
        """The dense ``[rows, 576, h, w]`` array (``None`` before the first mask)."""
        return self._dense

    @property
    def present(self) -> List[int]:
        """Keyframes whose mask is a row of :attr:`dense`, ascending."""
        return sorted(self._present)

    @property
    def extra(self) -> Dict[int, np.ndarray]:
        """Masks that do not fit :attr:`dense` (another shape), by keyframe."""
        return dict(self._extra)

    def _fits(self, k: int, m: np.ndarray) -> bool:
        return k >= 0 and m.ndim == 3 and (self._dense is None or m.shape == self._dense.shape[1:])

    def __setitem__(self, k, m) -> None:
        k = int(k)
        m = np.asarray(m)
        if not self._fits(k, m):
            self._extra[k] = m
            self._discard_row(k)
            return
        d = self._dense
        if d is None:
            d = np.zeros((max(self._rows, k + 1),) + m.shape, dtype=m.dtype)
        else:
            wide = np.result_type(d.dtype, m.dtype)
            if k >= d.shape[0] or wide != d.dtype:
                grown = np.zeros((max(k + 1, d.shape[0]),) + d.shape[1:], dtype=wide)
                grown[:d.shape[0]] = d
                d = grown
        d[k] = m
        self._dense = d
        self._present.add(k)
        self._extra.pop(k, None)

    def _discard_row(self, k: int) -> None:
        if k in self._present:
            self._present.discard(k)
            self._dense[k] = 0

    def __getitem__(self, k) -> np.ndarray:
        k = int(k)
        if k in self._extra:
            return self._extra[k]
        if k in self._present:
            return self._dense[k]
        raise KeyError(k)

    def __delitem__(self, k) -> None:
        k = int(k)
        if k in self._extra:
            del self._extra[k]
        elif k in self._present:
            self._discard_row(k)
        else:
            raise KeyError(k)

    def __iter__(self) -> Iterator[int]:
        return iter(sorted(self._present | set(self._extra)))

    def __len__(self) -> int:
        return len(self._present | set(self._extra))

    def __repr__(self) -> str:
        shape = None if self._dense is None else list(self._dense.shape)
        return f"UpmaskStore(keyframes={list(self)}, dense={shape})"

    def dense_view(self, n: int, dtype=None) -> Optional[Tuple[np.ndarray, List[int]]]:
        """``(dense[:n], keyframes of 0..n-1 without a mask)`` without copying, when the store
        holds nothing beside the dense array and ``dtype`` (if given) is its dtype; ``None``
        otherwise (the caller then assembles a copy)."""
        d = self._dense
        if d is None or self._extra or d.shape[0] < n:
            return None
        if dtype is not None and np.dtype(dtype) != d.dtype:
            return None
        return d[:n], [k for k in range(n) if k not in self._present]


class DroidVersionError(RuntimeError):
    """The DROID-SLAM code at hand lacks a name or a behaviour the exporter relies on."""


def _missing(obj, names) -> List[str]:
    return [n for n in names if not hasattr(obj, n)]


def check_api(obj, names, what: str) -> None:
    """Fails with a message naming every attribute of ``names`` that ``obj`` lacks."""
    miss = _missing(obj, names)
    if miss:
        raise DroidVersionError(
            f"DROID-SLAM {what} has no attribute(s) {', '.join(repr(m) for m in miss)}; "
            "the exporter knows princeton-vl/DROID-SLAM of 2022 (8016d2b) and 2025 (2dfd39f), "
            "see DROID_API in tools/droid_export/hooks.py")


def _bind(func: Callable, names: tuple, args: tuple, kwargs: dict, what: str) -> Dict[str, Any]:
    """The values of ``names`` in a call ``func(*args, **kwargs)``, defaults applied.

    Uses the signature when Python can read it, DROID's positional order otherwise."""
    try:
        sig = inspect.signature(func)
    except (TypeError, ValueError):
        sig = None
    if sig is not None:
        try:
            bound = sig.bind(*args, **kwargs)
            bound.apply_defaults()
            got = dict(bound.arguments)
        except TypeError as e:
            raise DroidVersionError(f"DROID-SLAM {what}: unexpected call ({e})") from e
    else:
        got = dict(zip(names, args))
        got.update(kwargs)
    return got


def _snapshot_rows(a, n: int) -> np.ndarray:
    return to_numpy(a[:n])


@dataclasses.dataclass
class Capture:
    """What DROID's last global BA step was given, as NumPy arrays.

    Notation: N keyframes (``video.counter``), E edges, coarse grid h × w.

    Frames and units are DROID's: ``poses`` are ``cam_from_world`` (T_cw)
    ``[tx, ty, tz, qx, qy, qz, qw]`` in DROID's scale (mean inverse depth ≈ 1: ``normalize()``
    runs at the start of the last backend call, 11 BA steps before the capture); ``disps``
    are inverse depths (that scale⁻¹) of the coarse pixels; ``intrinsics`` are coarse-grid pixels
    (full resolution / 8); ``target`` holds coarse-grid pixel coordinates ``(x, y)`` in frame
    ``jj[e]``; ``tstamp`` is DROID's stream index (whatever the caller passed to
    ``Droid.track``), not seconds.
    """

    poses: np.ndarray  # [N, 7] before the BA call
    disps: np.ndarray  # [N, h, w] before the BA call
    intrinsics: np.ndarray  # [N, 4]
    tstamp: np.ndarray  # [N]
    ii: np.ndarray  # [E] int64
    jj: np.ndarray  # [E] int64
    target: np.ndarray  # [E, h, w, 2]
    weight: np.ndarray  # [E, h, w, 2]
    damping: np.ndarray  # [N, h, w] raw (graph.damping), BA uses 0.2 · damping + 1e-7
    eta: np.ndarray  # [K, h, w] as passed to the BA (0.2 · damping[unique(ii)] + EP)
    upmask: Mapping[int, np.ndarray]  # keyframe -> [576, h, w] logits of the last step
    ba_params: Dict[str, Any]  # t0, t1, itrs, lm, ep, motion_only of the BA call
    poses_after: Optional[np.ndarray] = None  # [N, 7] after the BA call
    disps_after: Optional[np.ndarray] = None  # [N, h, w] after the BA call
    # [N, 8h, 8w] video.disps_up (only with DROID's --upsample): convex upsampling of `disps`
    # (before the BA call) with `upmask`, done by DROID inside the same step
    disps_up: Optional[np.ndarray] = None
    image_size: Optional[tuple] = None  # (H, W) of the video, when it says
    sensor_depth: bool = False  # any non-zero video.disps_sens
    stereo: bool = False  # video.stereo
    steps: Optional[int] = None  # steps of the update_lowmem call
    step: int = 0  # 0-based index of the captured step in that call
    backend_call: int = 0  # 0-based index of the update_lowmem call

    @property
    def n(self) -> int:
        return int(self.poses.shape[0])

    def upmask_array(self, dtype=None):
        """``[N, 576, h, w]`` logits and the keyframes that had none (filled with zeros,
        i.e. equal convex weights). ``dtype`` defaults to float16 when every mask is float16
        and to float32 otherwise. From an :class:`UpmaskStore` (what the hooks record) this
        is a view of its dense array, not a copy, whenever the dtype allows."""
        n = self.n
        h, w = self.disps.shape[1:3]
        if dtype is None:
            dtypes = {np.asarray(a).dtype for a in self.upmask.values()}
            dtype = np.float16 if dtypes == {np.dtype(np.float16)} else np.float32
        view = getattr(self.upmask, "dense_view", None)
        if view is not None:
            got = view(n, dtype)
            if got is not None and got[0].shape[1:] == (UPMASK_CHANNELS, h, w):
                return got
        out = np.zeros((n, UPMASK_CHANNELS, h, w), dtype=dtype)
        missing = []
        for k in range(n):
            m = self.upmask.get(k)
            if m is None:
                missing.append(k)
            else:
                out[k] = m
        return out, missing


class _CallState:
    """Per-``update_lowmem`` call bookkeeping."""

    def __init__(self, steps: Optional[int], backend_call: int):
        self.steps = steps
        self.backend_call = backend_call
        self.ba_calls = 0
        self.upmask = UpmaskStore()
        self.upmask_step: Optional[int] = None  # the step whose masks self.upmask holds
        self.capture: Optional[Capture] = None

    def capturing(self) -> bool:
        """Whether the current step is to be recorded: the last one when ``steps`` is known,
        each one (the latest wins) otherwise."""
        return self.steps is None or self.ba_calls == self.steps - 1


class DroidHooks:
    """Installs and removes the capture hooks; holds the latest :class:`Capture`.

    ``factor_graph_cls``: the class to wrap (default: DROID's ``factor_graph.FactorGraph``,
    imported, which needs DROID's ``droid_slam/`` folder on ``sys.path``).
    ``fix_tstamp``: shift ``video.tstamp`` when ``rm_keyframe`` did not (2022 code).
    ``capture_disps_up``: also copy ``video.disps_up`` (only meaningful with ``--upsample``).

    Use as a context manager or call :meth:`install` / :meth:`uninstall`.
    """

    def __init__(self, factor_graph_cls=None, fix_tstamp: bool = True,
                 capture_disps_up: bool = False, log: Optional[Callable[[str], None]] = None):
        self._cls = factor_graph_cls
        self.fix_tstamp = fix_tstamp
        self.capture_disps_up = capture_disps_up
        self.log = log or (lambda msg: None)
        self._orig: Dict[str, Callable] = {}
        self.last: Optional[Capture] = None
        self.backend_calls = 0
        self.tstamp_fixes = 0
        # (backend call, step) whose recording began but whose BA call never came
        self._unfinished: Optional[Tuple[int, int]] = None

    # ----- installation -----

    def _resolve_cls(self):
        if self._cls is not None:
            return self._cls
        mod_name, cls_name = DROID_API["module"]
        try:
            mod = __import__(mod_name)
        except ImportError as e:
            raise DroidVersionError(
                f"cannot import DROID-SLAM's {mod_name!r} ({e}); put the checkout's droid_slam/ "
                "folder on sys.path (run_euroc.py --droid DIR does) and install its CUDA "
                "extensions (python setup.py install)") from e
        if not hasattr(mod, cls_name):
            raise DroidVersionError(f"DROID-SLAM module {mod_name!r} has no class {cls_name!r}")
        self._cls = getattr(mod, cls_name)
        return self._cls

    def install(self) -> "DroidHooks":
        if self._orig:
            return self
        cls = self._resolve_cls()
        check_api(cls, DROID_API["graph_methods"], "FactorGraph")
        self._orig["update_lowmem"] = cls.update_lowmem
        hooks = self

        def update_lowmem(graph, *args, **kwargs):
            return hooks._update_lowmem(graph, args, kwargs)

        update_lowmem.__wrapped__ = self._orig["update_lowmem"]
        cls.update_lowmem = update_lowmem
        if self.fix_tstamp and hasattr(cls, "rm_keyframe"):
            self._orig["rm_keyframe"] = cls.rm_keyframe

            def rm_keyframe(graph, ix, *args, **kwargs):
                return hooks._rm_keyframe(graph, ix, args, kwargs)

            rm_keyframe.__wrapped__ = self._orig["rm_keyframe"]
            cls.rm_keyframe = rm_keyframe
        return self

    def uninstall(self) -> None:
        cls = self._cls
        for name, f in self._orig.items():
            setattr(cls, name, f)
        self._orig.clear()

    def __enter__(self) -> "DroidHooks":
        return self.install()

    def __exit__(self, *exc) -> None:
        self.uninstall()

    def result(self) -> Capture:
        """The capture of the last global BA step; fails clearly when there was none."""
        if self.last is None and self._unfinished is not None:
            call, step = self._unfinished
            raise DroidVersionError(
                f"global BA call {call + 1} ran the update operator of its step {step + 1} but "
                "never called video.ba afterwards, so that step (which superseded the earlier "
                "capture) was not captured; this DROID's FactorGraph.update_lowmem does not "
                "end each step with one DepthVideo.ba call")
        if self.last is None:
            raise DroidVersionError(
                "no global bundle adjustment was captured: FactorGraph.update_lowmem never ran "
                "its BA. Call Droid.terminate() (the synchronous Droid, not DroidAsync, whose "
                "backend runs in another process) after tracking, with the hooks installed "
                "before it")
        return self.last

    # ----- wrappers -----

    def _update_lowmem(self, graph, args, kwargs):
        orig = self._orig["update_lowmem"]
        check_api(graph, DROID_API["graph_attrs"], "FactorGraph instance")
        video = graph.video
        check_api(video, DROID_API["video_attrs"], "DepthVideo")
        bound = _bind(orig, (), (graph,) + tuple(args), kwargs, "FactorGraph.update_lowmem")
        steps = bound.get(DROID_API["steps_param"])
        steps = int(steps) if steps is not None else None
        state = _CallState(steps, self.backend_calls)
        self.backend_calls += 1

        orig_op = graph.update_op
        had_ba = "ba" in getattr(video, "__dict__", {})
        prev_ba = video.__dict__["ba"] if had_ba else None
        orig_ba = video.ba
        graph.update_op = self._wrap_update_op(orig_op, state, video)
        video.ba = self._wrap_ba(graph, video, orig_ba, state)
        try:
            result = orig(graph, *args, **kwargs)
        finally:
            graph.update_op = orig_op
            if had_ba:
                video.ba = prev_ba
            else:
                try:
                    del video.ba
                except AttributeError:
                    pass
        if state.capture is not None:
            self.last = state.capture
            self._unfinished = None
            self.log(f"droid_export: captured step {state.capture.step + 1}"
                     f"/{steps if steps is not None else '?'} of global BA call "
                     f"{state.backend_call + 1}: N={state.capture.n}, E={state.capture.ii.size}")
        return result

    def _begin_step(self, state: _CallState, video) -> None:
        """The first upmask chunk of a step to be recorded: a fresh dense store for N
        keyframes, and the captures this step supersedes (an earlier call's, or with an
        unknown step count the previous step's) are released now rather than after the step,
        so their upmasks do not stay in host memory next to the new one."""
        if state.upmask_step == state.ba_calls:
            return
        state.upmask_step = state.ba_calls
        state.upmask = UpmaskStore(rows=counter_value(video.counter))
        state.capture = None
        self.last = None
        self._unfinished = (state.backend_call, state.ba_calls)

    def _wrap_update_op(self, orig_op, state: _CallState, video):
        fwd = getattr(orig_op, "forward", orig_op)

        def update_op(*args, **kwargs):
            out = orig_op(*args, **kwargs)
            if state.capturing():
                got = _bind(fwd, DROID_API["update_op_params"], args, kwargs, "update operator")
                ii = got.get("ii")
                if ii is None or not isinstance(out, tuple) or \
                        len(out) < DROID_API["update_op_outputs"]:
                    raise DroidVersionError(
                        "DROID-SLAM update operator: expected a call with source frames 'ii' "
                        "returning (net, delta, weight, damping, upmask)")
                self._begin_step(state, video)
                self._record_upmask(state, to_numpy(ii).astype(np.int64).reshape(-1), out[4])
            return out

        return update_op

    @staticmethod
    def _record_upmask(state: _CallState, ii: np.ndarray, upmask) -> None:
        frames = np.unique(ii)
        m = to_numpy(upmask)
        if m.ndim == 4:
            m = m[None]
        if m.ndim != 5 or m.shape[0] != 1 or m.shape[1] != frames.size or \
                m.shape[2] != UPMASK_CHANNELS:
            raise DroidVersionError(
                f"DROID-SLAM update operator: upmask has shape {list(m.shape)}, expected "
                f"[1, {frames.size}, {UPMASK_CHANNELS}, h, w] (one mask per source frame of "
                "the chunk, in ascending order)")
        for k, f in enumerate(frames.tolist()):
            state.upmask[int(f)] = m[0, k]  # copied into the store's dense array

    def _wrap_ba(self, graph, video, orig_ba, state: _CallState):
        def ba(*args, **kwargs):
            if not state.capturing():
                out = orig_ba(*args, **kwargs)
                state.ba_calls += 1
                return out
            got = _bind(orig_ba, DROID_API["ba_params"], args, kwargs, "DepthVideo.ba")
            for name in ("target", "weight", "eta", "ii", "jj"):
                if name not in got:
                    raise DroidVersionError(f"DROID-SLAM DepthVideo.ba: no argument {name!r}")
            n = counter_value(video.counter)
            pre = {name: _snapshot_rows(getattr(video, name), n)
                   for name in ("poses", "disps", "intrinsics", "tstamp")}
            damping = _snapshot_rows(graph.damping, n)
            sens = getattr(video, "disps_sens", None)
            sensor_depth = bool(np.any(_snapshot_rows(sens, n) != 0)) if sens is not None else False
            # DROID upsampled the disparities before this call (update_lowmem's chunk loop),
            # from `disps` as they are now; the BA does not touch disps_up.
            disps_up = None
            if self.capture_disps_up and getattr(video, "disps_up", None) is not None:
                disps_up = _snapshot_rows(video.disps_up, n)
            out = orig_ba(*args, **kwargs)
            after_poses = _snapshot_rows(video.poses, n)
            after_disps = _snapshot_rows(video.disps, n)
            target = _edges_last(to_numpy(got["target"]), "target")
            weight = _edges_last(to_numpy(got["weight"]), "weight")
            image_size = None
            if hasattr(video, "ht") and hasattr(video, "wd"):
                image_size = (int(video.ht), int(video.wd))
            params = {k: _plain(got.get(k)) for k in ("t0", "t1", "itrs", "lm", "ep",
                                                      "motion_only")}
            cap = Capture(
                poses=pre["poses"], disps=pre["disps"], intrinsics=pre["intrinsics"],
                tstamp=pre["tstamp"],
                ii=to_numpy(got["ii"]).astype(np.int64).reshape(-1),
                jj=to_numpy(got["jj"]).astype(np.int64).reshape(-1),
                target=target, weight=weight, damping=damping, eta=to_numpy(got["eta"]),
                upmask=state.upmask, ba_params=params,
                poses_after=after_poses, disps_after=after_disps, disps_up=disps_up,
                image_size=image_size, sensor_depth=sensor_depth,
                stereo=bool(getattr(video, "stereo", False)),
                steps=state.steps, step=state.ba_calls, backend_call=state.backend_call)
            state.capture = cap
            state.upmask = UpmaskStore()
            state.ba_calls += 1
            return out

        return ba

    def _rm_keyframe(self, graph, ix, args, kwargs):
        orig = self._orig["rm_keyframe"]
        video = getattr(graph, "video", None)
        ts = getattr(video, "tstamp", None)
        before = None
        k = t = None
        if ts is not None and hasattr(video, "counter"):
            t = counter_value(video.counter)
            k = int(scalar(ix))
            if 0 <= k < t - 1:
                before = to_numpy(ts[k:k + 2])
        out = orig(graph, ix, *args, **kwargs)
        if before is not None and before[0] != before[1] and scalar(ts[k]) == before[0]:
            # DROID moved frame k+1.. down to k.. but left tstamp behind: do the same to it.
            src = ts[k + 1:t]
            src = src.clone() if hasattr(src, "clone") else src.copy()
            ts[k:t - 1] = src
            self.tstamp_fixes += 1
        return out


def _edges_last(a: np.ndarray, name: str) -> np.ndarray:
    """DROID's BA takes ``[E, 2, h, w]``; the contract stores ``[E, h, w, 2]``."""
    if a.ndim == 5 and a.shape[0] == 1:  # [1, E, h, w, 2] graph layout, already last
        return np.ascontiguousarray(a[0])
    if a.ndim != 4 or a.shape[1] != 2:
        raise DroidVersionError(
            f"DROID-SLAM DepthVideo.ba: {name} has shape {list(a.shape)}, expected [E, 2, h, w]")
    return np.ascontiguousarray(np.transpose(a, (0, 2, 3, 1)))


def _plain(v):
    v = scalar(v)
    if isinstance(v, (np.generic,)):
        return v.item()
    return v


def install(factor_graph_cls=None, **kwargs) -> DroidHooks:
    """Creates and installs :class:`DroidHooks` (see there for the arguments)."""
    return DroidHooks(factor_graph_cls, **kwargs).install()
