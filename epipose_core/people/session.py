"""The rig's stream of poses without ROS: synchronisation by corrected stamps, every camera's
tracks for self-calibration, the calibration with its retry policy and quality report, the
backlog of sets that wait for it, and the labels of every set once it is calibrated.

The calibration node feeds it each pose2d and publishes what comes out; it holds the node's
lock around every call but ``calibrate`` (which its worker thread runs on a snapshot of the
tracks). ``epipose calibrate`` drives the same session over a bag's detections. The
self-calibration itself and the labels are :mod:`.everyone`'s.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from ..cameras.calibration_files import (
    calibration_time_offsets,
    calibration_units,
    load_calibration,
    save_calibration,
)
from ..cameras.camera import Camera
from ..geometry import triangulate
from ..geometry.errors import InsufficientDataError
from ..geometry.floor import Floor, estimate_floor
from ..skeleton import foot_columns
from .bump import BumpEvent, BumpWatch
from .everyone import PeopleCalibration, PeopleLabeler, PersonLabel, calibrate_people
from .one_person import N_H36M, LabelingOptions, label_frames
from .placement import CameraPlacement
from .settings import RigSettings
from .sync import ApproximateTimeSync, SyncedSet
from .tracks import TrackHistory

__all__ = [
    "FLOOR_POSES",
    "CameraChange",
    "STAMP_REJECTIONS",
    "RigSession",
    "SetLabels",
    "calibration_quality",
    "known_calibration",
    "sync_settings",
]

# What the synchroniser's refusals of a stamp mean, for the node's warning.
STAMP_REJECTIONS = {
    "implausible": "is far ahead of the other cameras' newest stamps (max_stamp_lead_ms): "
    "refused, not taken as the rig's time",
    "out_of_order": "is not newer than this camera's previous pose2d",
}
# Offsets this close to those the sets were made with leave every frame in its set.
_RESYNC_NS = 1_000_000
# Labelled person-poses the floor is estimated from (a few seconds of one person at 30 Hz).
FLOOR_POSES = 100
# The H36M joints of a pose2d row (a detector's own keypoints follow them).
_H36M_COLUMNS = list(range(N_H36M))
# Poses the synchroniser keeps per camera while it waits for the others: 10 s at 30 Hz, the
# most one camera may fall behind the others while it is still arriving (arrival_grace_ms).
_SYNC_BUFFER = 300


def sync_settings(rig: RigSettings, min_cameras: int) -> dict:
    """``ApproximateTimeSync``'s keyword arguments from the rig's settings: the partial
    timeout never below the slop, the stamp lead never below either (0: any lead)."""
    slop_ms, timeout_ms, lead_ms = rig.slop_ms, rig.partial_timeout_ms, rig.max_stamp_lead_ms
    return dict(
        slop_ns=int(slop_ms * 1e6),
        min_sources=min_cameras,
        max_buffer=_SYNC_BUFFER,
        timeout_ns=int(max(timeout_ms, slop_ms) * 1e6),
        stopped_after_ns=int(rig.camera_stopped_ms * 1e6),
        max_lead_ns=int(max(lead_ms, timeout_ms, slop_ms) * 1e6) if lead_ms > 0 else None,
        jump_back_ns=int(rig.time_jump_back_ms * 1e6) if rig.time_jump_back_ms > 0 else None,
        arrival_grace_ns=int(rig.arrival_grace_ms * 1e6) if rig.arrival_grace_ms > 0 else None,
    )


@dataclass(frozen=True)
class SetLabels:
    """The labelled people of one synchronised set, and where each camera's copy goes.

    ``people`` are in id order; ``stamps`` and ``frame_ids`` map each camera index of the set
    to its pose2d's stamp (its own clock) and frame id (None: the camera's default frame); a
    camera left out of the set's labels (bumped, or joining) has no stamp: no label goes to it.
    ``bump`` is what the set changed of a bumped camera, if anything, and ``joined`` of a
    camera joining the rig ('joined' or 'refused').
    """

    people: list[PersonLabel]
    rejected: int
    stamps: dict[int, int]
    frame_ids: dict[int, str | None]
    bump: BumpEvent | None = None
    joined: BumpEvent | None = None


@dataclass(frozen=True)
class CameraChange:
    """What a new camera list changed (:meth:`RigSession.set_cameras`), by name.

    Attributes:
        added: new to the rig. Before the calibration they are simply part of it; after,
            each is placed against the others (its intrinsics needed) and then labels.
        removed: neither waited for nor labelled any more; a calibrated rig keeps their
            poses (camera 0's frame stays the rig's) for when they come back.
        returned: cameras of the calibrated rig that were removed and are back: labelled
            with their old poses, which the watch for a bumped camera checks.
    """

    added: list[str]
    removed: list[str]
    returned: list[str]


class RigSession:
    """Synchronised sets, tracks and a backlog for one rig.

    Args:
        cameras: the camera names, camera 0 first.
        options: the labelling options (``min_frames``, ``max_frames``, ``min_cameras``).
        sync_settings: ``ApproximateTimeSync``'s keyword arguments.
        backlog: sets kept until the calibration is done.
        known_offsets_s: (C,) the cameras' clock offsets when they are known, else None.
        max_offset_s: estimated offsets are searched within +-this.
    """

    def __init__(
        self,
        cameras: list[str],
        options: LabelingOptions,
        sync_settings: dict,
        backlog: int,
        known_offsets_s: np.ndarray | None = None,
        max_offset_s: float = 0.2,
        association_px: float | None = None,
        history_frames: int | None = None,
        rig: RigSettings | None = None,
    ):
        self.cameras = list(cameras)  # after the calibration only appended to: indices stay
        self.inactive: set[str] = set()  # removed from a calibrated rig (set_cameras)
        # cameras that joined a calibrated rig, by index: their placement and intrinsics
        self.joining: dict[int, tuple[CameraPlacement, Camera | None]] = {}
        self.joined: list[int] = []  # placed since the last calibration (refine_after_join)
        self.rig = rig  # its watch_cameras, drift_* and resection_* settings; None: no watch
        self.watch: BumpWatch | None = None  # the installed rig's watch for a bumped camera
        self._held: deque = deque()  # (SetLabels, views) held back: label_hold_sets
        self._held_lock = threading.Lock()
        self.known_offsets_s = known_offsets_s
        self.max_offset_s = max_offset_s
        self.association_px = association_px or RigSettings.association_px
        self.auto_calibrate = True  # False once the retries are spent
        self.options = options
        self.labeler: PeopleLabeler | None = None
        self.calibrated: list[Camera] | None = None  # set once the backlog is being labelled
        self.calibrating = False
        self.quality: dict[str, object] = {}
        self._keypoints: tuple[int, str] | None = None  # (per person, first camera) of the rig
        self.time_jumps = 0  # times the stamps went back and the stream started over
        self.floor: Floor | None = None  # the z-up frame on the floor, once labels found it
        self._floor_poses: list[np.ndarray] = []
        self._floor_feet: list[np.ndarray] = []  # (F, 3) per pose, F = 0 without foot keypoints
        self._sync_settings = dict(sync_settings)
        self.sync = ApproximateTimeSync(self.active_cameras, **self._sync_settings)
        # what the synchroniser subtracts from each camera's stamps (camera 0's clock)
        self.offsets_ns = np.zeros(len(self.cameras), dtype=np.int64)
        if known_offsets_s is not None:
            self.offsets_ns = np.round(np.asarray(known_offsets_s) * 1e9).astype(np.int64)
        self.history = TrackHistory(len(self.cameras), history_frames or options.max_frames)
        self.min_frames = options.min_frames
        self.backlog: deque = deque(maxlen=max(backlog, 1))

    @classmethod
    def from_settings(cls, rig: RigSettings, options: LabelingOptions) -> RigSession:
        """The session of the calibration node's settings."""
        offsets_ms = rig.time_offsets_ms
        known = np.asarray(offsets_ms, dtype=float) * 1e-3 if offsets_ms else None
        settings = sync_settings(rig, options.min_cameras)
        return cls(rig.cameras, options, settings, rig.backlog, known,
                   1e-3 * rig.max_time_offset_ms, rig.association_px, rig=rig)  # fmt: skip

    def check_keypoints(self, camera: str, keypoints: int) -> str | None:
        """Why a detection of ``keypoints`` per person does not fit this rig, or None: every
        camera's detections must have the count of the first, so that a set's views stack."""
        if self._keypoints is None:
            self._keypoints = (keypoints, camera)
        elif keypoints != self._keypoints[0]:
            return (
                f"{keypoints} keypoints per person, but this rig's detections have "
                f"{self._keypoints[0]} (first from {self._keypoints[1]}): run one detector "
                "backend for every camera, and restart this node to change it"
            )
        return None

    def add_pose(self, camera: str, item: tuple) -> tuple[list[SyncedSet], str | None]:
        """One camera's pose2d: the sets it completes, and the synchroniser's refusal of its
        stamp ('implausible' or 'out_of_order', see ``STAMP_REJECTIONS``) or None.

        Args:
            camera: the camera's name, one of ``cameras``.
            item: (stamp_ns, (P, K, 2) points, (P, K) confidences, (P,) track ids, frame_id),
                the stamp in that camera's clock; the sets carry the item as it is.
        """
        if camera not in self.active_cameras:
            raise ValueError(f"{camera} is not one of the rig's cameras {self.active_cameras}")
        index = self.cameras.index(camera)
        stamp_ns, points, confidence, ids = item[:4]
        jumps = self.sync.statistics.time_jumps
        sets = self.sync.add(camera, stamp_ns - int(self.offsets_ns[index]), item)
        rejection = self.sync.last_rejection
        if self.sync.statistics.time_jumps > jumps:
            # Time went back (a looped bag): the tracks of the old time would hold every newer
            # frame out, as tf2 clears its buffer. The calibration and the backlog stay.
            self.history = TrackHistory(len(self.cameras), self.history.max_frames)
            self.time_jumps += 1
        if rejection in STAMP_REJECTIONS:
            return sets, rejection
        last = self.history.last_stamp(index)
        if last is None or stamp_ns > last:
            self.history.add(index, stamp_ns, points, confidence, ids)
        return sets, None

    def frames_collected(self) -> int:
        """Frames with people of the camera ranked ``min_cameras`` by that count."""
        seen = sorted(self.history.frames_with_people(c) for c in range(self.history.n_cameras))
        return seen[-self.options.min_cameras]

    def ready(self) -> bool:
        """Whether ``min_cameras`` cameras have each seen people in ``min_frames`` frames."""
        return self.frames_collected() >= self.min_frames

    def should_calibrate(self) -> bool:
        """Whether to start a self-calibration now: none done or running, retries left, and
        enough frames collected."""
        return (
            self.calibrated is None
            and self.auto_calibrate
            and not self.calibrating
            and self.ready()
        )

    def should_refine(self) -> bool:
        """Whether to calibrate the rig again now that cameras joined it (``refine_after_join``):
        each has seen people in ``min_frames`` frames, no camera is removed, and no calibration
        runs (the labels go on with the rig as placed meanwhile)."""
        return (
            self.rig is not None
            and self.rig.refine_after_join
            and bool(self.joined)
            and not self.inactive
            and not self.joining
            and not self.calibrating
            and self.auto_calibrate
            and all(self.history.frames_with_people(c) >= self.min_frames for c in self.joined)
        )

    def must_hold(self) -> bool:
        """Whether a new set waits in the backlog: the rig is not calibrated yet, or a
        recalibration runs while older sets still wait (so that they keep their order)."""
        return self.calibrated is None or (self.calibrating and bool(self.backlog))

    def hold(self, synced: SyncedSet) -> bool:
        """Keep a set until the calibration is done; True when the oldest had to go for it."""
        full = len(self.backlog) == self.backlog.maxlen
        self.backlog.append(synced)
        return full

    def next_held(self) -> SyncedSet | None:
        """The oldest set held, taken out, or None."""
        return self.backlog.popleft() if self.backlog else None

    def flush(self) -> list[SyncedSet]:
        """The sets the synchroniser still holds (the input has ended)."""
        return list(self.sync.flush())

    def poll(self) -> list[SyncedSet]:
        """The sets the synchroniser held for a camera's late poses that may go now: that
        camera has been silent for ``arrival_grace_ms`` (the input paused)."""
        return list(self.sync.poll())

    def resynchronise(self, offsets_ns: np.ndarray) -> None:
        """Use new clock offsets from now on: the backlog's sets, and what the synchroniser
        still holds, are synchronised again with them."""
        if np.abs(offsets_ns - self.offsets_ns).max() < _RESYNC_NS:
            return
        held = list(self.backlog) + self.sync.flush()
        messages = sorted(
            (item[0] - int(offsets_ns[self.cameras.index(camera)]), camera, item)
            for synced in held
            for camera, (_, item) in synced.members.items()
            if camera in self.active_cameras  # a camera removed since: its views go
        )
        self.offsets_ns = np.asarray(offsets_ns, dtype=np.int64)
        self.sync = ApproximateTimeSync(self.active_cameras, **self._sync_settings)
        self.backlog.clear()
        for corrected, camera, item in messages:
            self.backlog.extend(self.sync.add(camera, corrected, item))

    @property
    def active_cameras(self) -> list[str]:
        """The cameras the rig listens to, in index order (removed ones left out)."""
        return [camera for camera in self.cameras if camera not in self.inactive]

    def set_cameras(self, names: list[str]) -> CameraChange:
        """Listen to the cameras ``names`` from now on (call :meth:`flush` first: the sets
        the synchroniser holds are made with the old list).

        Before the calibration the rig becomes ``names`` in that order, the tracks of the
        cameras that stay kept; after it, camera indices stay: a new camera is appended and
        placed against the others before it labels (:meth:`set_intrinsics` gives it its
        intrinsics), a removed one is kept, unheard, with its pose.

        Raises:
            ValueError: fewer than two or repeated names, or a calibration under way.
        """
        names = list(names)
        if len(names) < 2 or len(set(names)) != len(names):
            raise ValueError(f"a rig needs two or more different cameras, got {names}")
        if self.calibrating:
            raise ValueError("a calibration is under way: change the cameras once it is done")
        active = self.active_cameras
        added = [name for name in names if name not in self.cameras]
        removed = [name for name in active if name not in names]
        returned = [name for name in names if name in self.inactive]
        if self.calibrated is None:
            self._restart_collection(names)
        else:
            for name in added:
                self._add_to_calibrated_rig(name)
            self.inactive = (self.inactive | set(removed)) - set(returned)
            for name in removed + returned:  # an unplaced camera starts its placement over
                index = self.cameras.index(name)
                if index in self.joining:
                    self._start_placement(index)
        self.sync = ApproximateTimeSync(self.active_cameras, **self._sync_settings)
        return CameraChange(added, removed, returned)

    def forget_calibration(self) -> None:
        """Make the rig uncalibrated, with the cameras it listens to now in index order and
        their tracks kept: a recalibration of a rig whose cameras changed starts from these
        (call :meth:`flush` and release the held labels first: their indices are the old)."""
        active = self.active_cameras
        self._restart_collection(active)
        self.inactive, self.joining, self.joined = set(), {}, []
        self.calibrated, self.labeler, self.watch = None, None, None
        self.sync = ApproximateTimeSync(self.active_cameras, **self._sync_settings)

    def _restart_collection(self, names: list[str]) -> None:
        """Before a calibration: the rig is ``names``, the tracks of the cameras that stay
        kept (clock offsets known for them too, against the new camera 0)."""
        columns = [self.cameras.index(n) if n in self.cameras else None for n in names]
        self.history = self.history.select(columns)
        offsets = np.array([self.offsets_ns[c] if c is not None else 0 for c in columns])
        self.offsets_ns = (offsets - offsets[0]).astype(np.int64)
        if self.known_offsets_s is not None:
            self.known_offsets_s = self.offsets_ns / 1e9
        self.cameras[:] = names  # in place: the node's outputs share the list

    def _add_to_calibrated_rig(self, name: str) -> None:
        self.cameras.append(name)
        index = len(self.cameras) - 1
        self.offsets_ns = np.append(self.offsets_ns, 0)  # its clock: camera 0's until known
        if self.known_offsets_s is not None:
            self.known_offsets_s = np.append(self.known_offsets_s, 0.0)
        self.history = self.history.select([*range(self.history.n_cameras), None])
        self._start_placement(index)

    def _start_placement(self, index: int) -> None:
        assert self.rig is not None, "a rig's settings are needed to place a camera"
        _, intrinsics = self.joining.get(index, (None, None))
        placement = CameraPlacement(index, self.rig, self.options.min_confidence, False)
        self.joining[index] = (placement, intrinsics)

    def set_intrinsics(self, name: str, camera: Camera, guessed: bool = False) -> None:
        """The intrinsics of ``name``, a camera joining the calibrated rig (its pose is found
        from the people; with ``guessed``, its focal length too: ``camera`` is
        ``guessed_camera``'s); ignored for any other camera."""
        index = self.cameras.index(name) if name in self.cameras else None
        if index in self.joining:
            placement, _ = self.joining[index]
            placement.find_focal = guessed
            self.joining[index] = (placement, camera)

    def calibrate(
        self,
        intrinsics: list[Camera],
        history: TrackHistory | None = None,
        estimate_focal: np.ndarray | None = None,
    ) -> PeopleCalibration:
        """Self-calibrate from a snapshot of the tracks (the session's own when None) and
        record its :func:`calibration_quality` (``calibrate_people``; raises what it raises);
        ``estimate_focal`` (C,) marks the cameras whose focal length is to be found."""
        started = time.perf_counter()
        found = calibrate_people(
            history or self.history,
            intrinsics,
            self.options,
            self.known_offsets_s,
            self.max_offset_s,
            estimate_focal=estimate_focal,
        )
        known = self.known_offsets_s is not None
        self.quality = calibration_quality(found, time.perf_counter() - started, known)
        return found

    def install(self, cameras: list[Camera], offsets_s: np.ndarray | None) -> PeopleLabeler:
        """Label with ``cameras`` from now on, synchronising by ``offsets_s`` (C,) when given;
        the caller then labels the backlog (:meth:`next_held`) and sets :attr:`calibrated`."""
        self.labeler = PeopleLabeler(cameras, self.options, self.association_px)
        self.joined = []  # calibrated with the rest now
        self.floor, self._floor_poses, self._floor_feet = None, [], []  # a new rig: its floor
        watched = self.rig is not None and self.rig.watch_cameras and len(cameras) >= 3
        self.watch = (
            BumpWatch(len(cameras), self.rig, self.options.min_confidence)
            if watched and self.rig is not None
            else None
        )
        if offsets_s is not None:
            offsets_ns = np.round(np.asarray(offsets_s) * 1e9).astype(np.int64)
            # An offset within the slop leaves every frame in its set; applied, two small ones
            # of opposite signs could spread a frame over more than the slop.
            small = np.abs(offsets_ns) < self._sync_settings["slop_ns"]
            offsets_ns[small & (self.known_offsets_s is None)] = 0
            self.quality["sync_offsets_ms"] = [round(int(v) / 1e6, 2) for v in offsets_ns]
            self.resynchronise(offsets_ns)
        return self.labeler

    def _views(self, synced: SyncedSet) -> tuple[dict, dict[int, int], dict[int, str | None]]:
        """A set's views by camera index ((P, K, 2) points, (P, K) confidences, (P,) ids),
        their stamps and frame ids."""
        views, stamps, frame_ids = {}, {}, {}
        for camera, (_, item) in synced.members.items():
            assert isinstance(item, tuple)  # the sets carry add_pose's items as they are
            if camera not in self.cameras:  # held from before the camera list changed
                continue
            stamp_ns, points, confidence, ids, frame_id = item
            index = self.cameras.index(camera)
            views[index], stamps[index] = (points, confidence, ids), stamp_ns
            frame_ids[index] = frame_id or None
        return views, stamps, frame_ids

    def label_and_hold(
        self, labeler: PeopleLabeler, synced: SyncedSet
    ) -> tuple[SetLabels, list[SetLabels]]:
        """:meth:`label` the set, then hold its labels back ``label_hold_sets`` sets (with a
        watch). A camera the watch names in this set is taken out of every held set's labels
        (each person triangulated again without it, ids kept), so that none goes out with its
        pose in doubt. Returns this set's labels (for its ``bump``; not to publish yet) and the
        sets released, oldest first, to publish."""
        found, views = self._label(labeler, synced)
        hold = self.rig.label_hold_sets if self.rig is not None and self.watch else 0
        if hold == 0:
            return found, [found]
        with self._held_lock:  # the node's worker labels its backlog beside the executor
            if found.bump is not None and found.bump.kind == "named":
                camera = found.bump.camera
                self._held = deque(
                    (self._without(labeler, labels, views, camera), views)
                    for labels, views in self._held
                )
            self._held.append((found, views))
            released = []
            while len(self._held) > hold:
                released.append(self._held.popleft()[0])
        return found, released

    def release_held(self) -> list[SetLabels]:
        """Every held set's labels, oldest first (the input ended or paused)."""
        with self._held_lock:
            released = [labels for labels, _ in self._held]
            self._held.clear()
        return released

    def _without(
        self, labeler: PeopleLabeler, labels: SetLabels, views: dict, camera: int
    ) -> SetLabels:
        """A held set's labels with ``camera``'s view taken out: each person it saw is
        triangulated again from the others (dropped, and counted rejected, if they no longer
        make a label)."""
        if camera not in labels.stamps:
            return labels
        people, rejected = [], labels.rejected
        for person in labels.people:
            rows = {c: row for c, row in person.detections.items() if c != camera}
            if len(rows) == len(person.detections):
                people.append(person)
                continue
            points, confidence = _person_views(views, rows, len(labeler.cameras), _H36M_COLUMNS)
            label = label_frames(
                labeler.cameras, points[:, None], confidence[:, None], self.options
            )[0]
            if label.accepted and len(rows) >= self.options.min_cameras:
                people.append(PersonLabel(person.person_id, label, rows))
            else:
                rejected += 1
        stamps = {c: stamp for c, stamp in labels.stamps.items() if c != camera}
        return replace(labels, people=people, rejected=rejected, stamps=stamps)

    def label(self, labeler: PeopleLabeler, synced: SyncedSet) -> SetLabels:
        """Every person of one set (items as :meth:`add_pose` took them), by ``labeler``."""
        return self._label(labeler, synced)[0]

    def _label(self, labeler: PeopleLabeler, synced: SyncedSet) -> tuple[SetLabels, dict]:
        """:meth:`label`'s labels, and the views (:meth:`_views`) they were made from."""
        views, stamps, frame_ids = self._views(synced)
        # a joining camera has no pose to label with: its views are paired with the labels
        placing = {index: views.pop(index) for index in list(views) if index in self.joining}
        for index in self.joining:
            stamps.pop(index, None)
        watch = self.watch
        if watch is None:
            people, rejected = labeler.label(synced.stamp_ns, views)
            self._collect_floor(labeler, people, views)
            joined = self._place(labeler, people, placing)
            return SetLabels(people, rejected, stamps, frame_ids, joined=joined), views
        suspended, event = watch.suspended, None
        if suspended is not None:  # named: its views wait for its new pose, off the labels
            held_out = views.pop(suspended, None)
            stamps.pop(suspended, None)
            people, rejected = labeler.label(synced.stamp_ns, views)
            if held_out is not None:
                self._pair(watch, people, held_out)
                event = self._try_resection(watch, labeler)
        else:
            verdict: list = [None, None]  # (camera left out, event), once the people are known

            def leave_out(points: np.ndarray, confidence: np.ndarray) -> int | None:
                verdict[:] = watch.judge(labeler.cameras, points, confidence)
                return verdict[0]

            people, rejected = labeler.label(synced.stamp_ns, views, leave_out)
            camera, event = verdict
            if camera is not None:  # no label in its frame either
                stamps.pop(camera, None)
        self._collect_floor(labeler, people, views)
        joined = self._place(labeler, people, placing)
        return SetLabels(people, rejected, stamps, frame_ids, event, joined), views

    @staticmethod
    def _pair(
        placement: BumpWatch | CameraPlacement,
        people: list[PersonLabel],
        view: tuple[np.ndarray, ...],
    ) -> None:
        """Pair a camera's detections (suspended, or joining) with the joints the others
        triangulated, where the set holds one person in its view and one label: with several,
        which of its detections is whom would need its pose, the one unknown or in doubt."""
        points, confidence = view[0], view[1]
        if len(points) != 1 or len(people) != 1:
            return
        label = people[0].label
        world = np.where(label.confidence[:, None] > 0, label.points3d, np.nan)
        placement.collect(world, points[0, :N_H36M], confidence[0, :N_H36M])

    def _place(
        self, labeler: PeopleLabeler, people: list[PersonLabel], placing: dict
    ) -> BumpEvent | None:
        """Pair each joining camera's views of this set, and place the next one in line once
        it has enough (cameras join the labels in index order): 'joined' (it labels from the
        next set on), 'refused' or None."""
        for index, view in placing.items():
            self._pair(self.joining[index][0], people, view)
        index = len(labeler.cameras)
        placement, intrinsics = self.joining.get(index, (None, None))
        if placement is None or intrinsics is None or not placement.due:
            return None
        found, reason = placement.attempt(intrinsics)
        if reason:
            return BumpEvent(index, "refused", found, reason)
        assert found is not None
        labeler.add_camera(found.camera)
        del self.joining[index]
        self.joined.append(index)
        self.calibrated = labeler.cameras
        if self.watch is not None:
            self.watch.add_camera()
        elif self.rig is not None and self.rig.watch_cameras and len(labeler.cameras) >= 3:
            self.watch = BumpWatch(len(labeler.cameras), self.rig, self.options.min_confidence)
        return BumpEvent(index, "joined", found)

    def _try_resection(self, watch: BumpWatch, labeler: PeopleLabeler) -> BumpEvent | None:
        """Re-estimate the suspended camera when it is due; install it if it passes."""
        index = watch.suspended
        assert index is not None
        event = watch.try_resection(labeler.cameras[index])
        if event is not None and event.kind == "re-estimated" and event.resection is not None:
            labeler.replace_camera(index, event.resection.camera)
            self.calibrated = labeler.cameras
        return event

    def bump_errors(self) -> np.ndarray:
        """(C,) each camera's windowed leave-one-out error (pixels), NaN where unknown."""
        if self.watch is None:
            return np.full(len(self.cameras), np.nan)
        errors = np.full(len(self.cameras), np.nan)
        watched = self.watch.monitor.state.window_median_px
        errors[: len(watched)] = watched  # a camera still joining has none
        return errors

    def bump_values(self) -> dict[str, object]:
        """The watch for a bumped camera's diagnostics (:meth:`BumpWatch.values`), or {}."""
        if self.watch is None:
            return {}
        return self.watch.values(self.cameras[: self.watch.monitor.n_cameras])

    def camera_values(self) -> dict[str, object]:
        """Diagnostics of a changed camera list: each joining camera's placement, the cameras
        removed; {} for a rig as it started."""
        values: dict[str, object] = {}
        for index, (placement, intrinsics) in self.joining.items():
            name = self.cameras[index]
            if name in self.inactive:
                continue
            values[f"joining/{name}"] = (
                f"placing ({placement.paired}/{placement.needed} sets)"
                if intrinsics is not None
                else "waiting for a camera_info with its K"
            )
        if self.inactive:
            values["cameras_removed"] = sorted(self.inactive)
        return values

    def _collect_floor(
        self,
        labeler: PeopleLabeler,
        people: list[PersonLabel],
        views: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    ) -> None:
        """Keep the first FLOOR_POSES labels, with their feet where the detector has them;
        estimate the floor once they are in."""
        if self.floor is not None or self.options.person_height <= 0:
            return  # found, or no metric scale to know an ankle's height by
        self._floor_poses += [person.label.points3d for person in people]
        self._floor_feet += [self._feet(labeler, person, views) for person in people]
        if len(self._floor_poses) < FLOOR_POSES:
            return
        widths = {len(feet) for feet in self._floor_feet}  # 0: a detector without feet
        feet = np.stack(self._floor_feet) if len(widths) == 1 and widths != {0} else None
        try:
            self.floor = estimate_floor(
                np.stack(self._floor_poses), self.options.person_height, feet=feet
            )
        except InsufficientDataError:  # too many without ankles: keep collecting
            self._floor_poses = self._floor_poses[-FLOOR_POSES:]
            self._floor_feet = self._floor_feet[-FLOOR_POSES:]
            return
        self.quality["floor"] = {
            "up_from": self.floor.up_from,
            "height_from": self.floor.height_from,
            "poses": self.floor.poses,
            "tilt_deg": round(self.floor.tilt_deg, 2),
        }
        self._floor_poses, self._floor_feet = [], []

    def _feet(
        self,
        labeler: PeopleLabeler,
        person: PersonLabel,
        views: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    ) -> np.ndarray:
        """(F, 3) the person's heels and toes triangulated from the views that made the label,
        in camera 0's frame (NaN where fewer than two views agree); (0, 3) without them."""
        widths = {views[camera][0].shape[1] for camera in person.detections}
        columns = foot_columns(widths.pop()) if len(widths) == 1 else []
        if not columns:  # no feet, or cameras with different detectors
            return np.zeros((0, 3))
        points, confidence = _person_views(views, person.detections, len(labeler.cameras), columns)
        confidence[confidence < self.options.min_confidence] = 0.0
        points[confidence == 0] = np.nan
        return triangulate(
            points, labeler.cameras, confidence, "robust", self.options.max_reprojection_px
        )

    def save(self, path: str, cameras: list[Camera], offsets_s: np.ndarray | None) -> None:
        """Write the calibration with what :attr:`quality` says of its units and scale."""
        units, scale = self.quality.get("units"), self.quality.get("scale")
        note = self.quality.get("time_offsets")
        focal_std = self.quality.get("focal_std_px")  # focal lengths found from the people
        save_calibration(
            path,
            cameras,
            units=None if units is None else str(units),
            scale=None if scale is None else str(scale),
            time_offsets_s=None if offsets_s is None else [float(v) for v in offsets_s],
            time_offsets_note=None if note is None else str(note),
            focal_std_px=[float(v) for v in focal_std] if isinstance(focal_std, list) else None,
        )

    def state(self) -> str:
        """'calibrating', 'calibrated' or how far the collection has come."""
        if self.calibrating:
            return "calibrating"
        if self.calibrated is not None:
            return "calibrated"
        return f"collecting {self.frames_collected()}/{self.min_frames} frames"

    def view_repairs(self) -> dict[str, int]:
        """Per camera, the labelled people whose left and right the other views swapped, and
        the body parts no other view confirmed (dropped before triangulating)."""
        if self.labeler is None:
            return {}
        counts = {"left_right_repairs": self.labeler.left_right_repairs,
                  "unconfirmed_parts": self.labeler.unconfirmed_parts}  # fmt: skip
        return {
            f"{name}/{camera}": int(count)
            for name, per_camera in counts.items()
            for camera, count in zip(self.cameras, per_camera, strict=False)  # joining: none
        }

    def failed(self, frames: int) -> bool:
        """After a failed calibration from ``frames``: try again with twice the data, as long
        as the history can hold it; False when no automatic retry is left."""
        retry_at = 2 * max(frames, 1)
        if retry_at <= self.options.max_frames:
            self.min_frames = retry_at
            return True
        self.auto_calibrate = False
        return False


def _person_views(
    views: dict, rows: dict[int, int], n_cameras: int, columns: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """(C, K, 2) pixels and (C, K) confidences of one person's ``columns``: row ``rows[c]`` of
    camera c's view (:meth:`RigSession._views`), NaN and 0 for a camera not in ``rows``."""
    points = np.full((n_cameras, len(columns), 2), np.nan)
    confidence = np.zeros((n_cameras, len(columns)))
    for camera, row in rows.items():
        points[camera] = views[camera][0][row, columns]
        confidence[camera] = views[camera][1][row, columns]
    return points, confidence


def calibration_quality(found: PeopleCalibration, seconds: float, known_offsets: bool) -> dict:
    """The figures a calibration is judged by, plain values: frames, people, seconds,
    reprojection and inliers per camera, scale, the clock offsets and what became of them."""
    result, offsets = found.result, found.offsets.offsets_s
    quality = {
        "frames": found.frames,
        "people": len(found.people.tracks),
        "seconds": round(seconds, 2),
        "reprojection_px": [round(float(v), 2) for v in result.reprojection_error_px],
        "inlier_fraction": [round(float(v), 3) for v in result.inlier_fraction],
        "scale": result.scale,
        "time_offsets_ms": [round(1e3 * float(v), 2) for v in offsets],
        "time_offsets": "known" if known_offsets else "estimated",
    }
    if result.focal_std is not None:  # focal lengths found from the people
        quality["focal_lengths_px"] = [round(camera.focal_length, 1) for camera in result.cameras]
        quality["focal_std_px"] = [round(float(v), 2) for v in result.focal_std]
    if found.ignored_offsets_s is not None:
        ignored = [round(1e3 * float(v), 2) for v in found.ignored_offsets_s]
        quality["time_offsets_ignored_ms"] = ignored
        quality["time_offsets"] = (
            f"estimated; {ignored} ms lie below half a frame "
            f"({1e3 * found.min_offset_s:.1f} ms) and were counted as none"
        )
    if found.rejected_offsets_s is not None:
        rejected = [round(1e3 * float(v), 2) for v in found.rejected_offsets_s]
        quality["time_offsets_rejected_ms"] = rejected
        quality["time_offsets"] = (
            f"estimated {rejected} ms, not used: the rig did not calibrate with them"
        )
    return quality


def known_calibration(
    path: str, cameras: list[str], known_offsets_s: np.ndarray | None = None
) -> tuple[list[Camera], np.ndarray | None, dict]:
    """A calibration file's cameras in the order of ``cameras``, their clock offsets (the
    given ones, else the file's, against camera 0, else None) and its quality entry.

    Raises:
        ValueError: the file lacks one of ``cameras`` (naming those it has).
    """
    found = load_calibration(path)
    by_name = {camera.name: camera for camera in found}
    missing = [camera for camera in cameras if camera not in by_name]
    if missing:
        raise ValueError(f"{path} has no camera(s) {missing}; it has {sorted(by_name)}")
    offsets = known_offsets_s
    file_offsets = calibration_time_offsets(path)
    if offsets is None and file_offsets is not None:
        # the file's offsets are in its camera order; ours follow 'cameras'
        by_camera = dict(zip([camera.name for camera in found], file_offsets, strict=True))
        offsets = np.array([by_camera[camera] for camera in cameras])
        offsets -= offsets[0]
    quality: dict = {"source": path, "scale": "known_extrinsics", "units": calibration_units(path)}
    if offsets is not None:
        quality["time_offsets_ms"] = [round(1e3 * float(v), 2) for v in offsets]
    return [by_name[camera] for camera in cameras], offsets, quality
