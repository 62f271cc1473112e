"""The repair loop of the model check: map, check, and repair while the largest model has
misplaced cameras (:func:`map_with_silhouette_check`).

Every repair is one round (:func:`_try_round`): edit the verified pairs in the database,
build a model (the mapper, or the model with placed cameras inserted and re-triangulated),
check it, and keep it when it is better; else the edits are undone and the previous
models restored. The rounds share one :class:`_Rounds` state.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pycolmap

from sadnet_sfm.sfm.check.config import ModelCheckConfig
from sadnet_sfm.sfm.check.geometry import Outline, Pair, Pose, mask_outline, tangency_errors
from sadnet_sfm.sfm.check.placement import (
    ClusterPlacement,
    Resection,
    insert_poses,
    place_cluster,
    resect_image,
    without_images,
)
from sadnet_sfm.sfm.check.scoring import (
    ModelCheck,
    check_model,
    epipolar_share,
    pair_support,
    supporting_pairs,
    weakly_supported,
)
from sadnet_sfm.sfm.database import DatabaseContents, read_database, write_two_view_geometries
from sadnet_sfm.sfm.mapping import (
    MappingConfig,
    filter_and_adjust,
    map_subset,
    retriangulate,
    run_mapping_models,
    write_models,
)

logger = logging.getLogger("sadnet_sfm")

Models = list[pycolmap.Reconstruction]
Geometries = dict[Pair, pycolmap.TwoViewGeometry]


def map_with_silhouette_check(
    database_path: str | Path,
    image_dir: str | Path,
    output_dir: str | Path,
    masks: dict[str, np.ndarray],
    mapper: Literal["incremental", "global"] = "incremental",
    options: MappingConfig | None = None,
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> tuple[Models, dict[str, Any]]:
    """Mapping, then repair rounds while the largest model has misplaced cameras.

    After the first mapping and check: the cameras of the mapper's other models are placed
    into the largest (``conf.place_models``); then each round either resects the few
    misplaced cameras, or maps the images outside the consistent group alone and places
    the sub-models (``conf.place_clusters``), or deletes the verified pairs that support
    the misplacement (:func:`supporting_pairs`) and maps again; the images still outside
    are placed by resection (:func:`_register_remaining`); with GLOMAP, last, the weakly
    supported cameras are registered again (``conf.recheck_support``). The returned model
    then gets the observation filter and re-triangulation of ``options``
    (:func:`sadnet_sfm.sfm.mapping.filter_and_adjust`), which the rounds leave out.

    Returns:
        (models, largest first, as :func:`run_mapping_models`; info dict with
        ``rounds``, ``deleted_pairs``, ``restored_pairs``, ``misplaced`` (names in the
        returned model) and ``consistent`` (size of its consistent group)).
    """
    final_options = options if options is not None else MappingConfig()
    # rounds without the observation filter (resection needs the tracks it removes) and
    # without re-triangulation; both run once on the returned model
    round_options = dataclasses.replace(final_options, final_filter_rel=0.0,
                                        final_retriangulate=False)
    database_path, output_dir = Path(database_path), Path(output_dir)
    recs = run_mapping_models(database_path, image_dir, output_dir, mapper, round_options)
    check = check_model(recs[0], masks, conf)
    info: dict[str, Any] = {"rounds": 1, "deleted_pairs": 0, "restored_pairs": 0}
    st = _Rounds(database_path, image_dir, output_dir, masks, mapper, round_options, conf,
                 info)
    _log_check(check)
    if conf.place_models and len(recs) > 1:
        recs, check = _place_other_models(recs, check, st)
    recs, check, resected = _repair_rounds(recs, check, st)
    if (st.deleted or check.misplaced) and check is not resected:
        recs, check = _register_remaining(recs, check, st)
    if mapper == "global" and conf.recheck_support:
        recs, check = _recheck_support(recs, check, st)
    _final_polish(recs, st, final_options)
    info["misplaced"] = list(check.misplaced)
    info["consistent"] = len(check.group)
    return recs, info


@dataclass
class _Rounds:
    """What the rounds of :func:`map_with_silhouette_check` share: where they map, the
    masks, the mapper and its round options, the check's options, the result's info dict
    and the pairs deleted so far (with their geometries, to write back)."""

    database_path: Path
    image_dir: str | Path
    output_dir: Path
    masks: dict[str, np.ndarray]
    mapper: Literal["incremental", "global"]
    options: MappingConfig
    conf: ModelCheckConfig
    info: dict[str, Any]
    deleted: Geometries = field(default_factory=dict)

    @functools.cached_property
    def outlines(self) -> dict[str, Outline | None]:
        """Mask outline of every image (:func:`mask_outline`), computed once."""
        return {n: mask_outline(m, self.conf.border_px, self.conf.border_rel)
                for n, m in self.masks.items()}

    def candidates(self, contents: DatabaseContents) -> Geometries:
        """Every verified pair, kept in the database (``contents``) or deleted so far.
        Deleting a pair moves it to ``deleted`` and restoring one moves it back, so this
        union does not change over the rounds."""
        return {**contents.two_view_geometries, **self.deleted}

    def mapping(self, start: pycolmap.Reconstruction | None, mapper: str | None = None
                ) -> Callable[[int], Models]:
        """A round's model builder: the mapper from ``start`` (None: from scratch), with
        the random seed moved by the attempt (:func:`_reseeded`)."""
        def build(attempt: int) -> Models:
            return run_mapping_models(self.database_path, self.image_dir, self.output_dir,
                                      mapper or self.mapper, _reseeded(self.options, attempt),
                                      start)
        return build


@dataclass
class PairEdits:
    """The verified pairs a round writes back (``back``) and deletes (``remove``)."""

    back: Geometries = field(default_factory=dict)
    remove: Geometries = field(default_factory=dict)

    def apply(self, database_path: Path) -> None:
        if self.back:
            write_two_view_geometries(database_path, self.back)
        _delete_pairs(database_path, self.remove)

    def undo(self, database_path: Path) -> None:
        _delete_pairs(database_path, self.back)
        if self.remove:
            write_two_view_geometries(database_path, self.remove)


def _try_round(
    st: _Rounds,
    recs: Models,
    edits: PairEdits,
    build: Callable[[int], Models],
    accept: Callable[[Models, ModelCheck], bool],
    attempts: int = 1,
    mapped: bool = True,
    what: str = "silhouette model check",
    action: str = "re-mapping",
    rollback: str | None = None,
) -> tuple[Models, ModelCheck] | None:
    """One round: apply ``edits``, build the models (``build(attempt)``; up to ``attempts``
    tries, each with another seed), check the largest and return (models, check) when
    ``accept(models, check)``; else undo the edits, restore ``recs`` and return None.
    ``mapped``: ``build`` ran the mapper, which wrote its models to the output folder
    (else they are written here when accepted)."""
    edits.apply(st.database_path)
    for attempt in range(attempts):
        try:
            new = build(attempt)
            new_check = check_model(new[0], st.masks, st.conf) if new else None
        except (RuntimeError, IndexError) as exc:
            # pycolmap's warm start can raise IndexError ("unordered_map::at") once pairs
            # of its start model were deleted
            logger.warning("%s: %s failed (%s)", what, action, exc)
            new, new_check = [], None
        st.info["rounds"] += 1
        if new_check is not None and accept(new, new_check):
            if not mapped:
                write_models(new, st.output_dir)
            return new, new_check
        if attempt + 1 < attempts:
            # under load the multi-threaded mapper can end a round in a worse model
            logger.info("%s: no improvement; mapping again with another seed", what)
    logger.info(rollback or f"{what}: no improvement; restoring the previous model")
    edits.undo(st.database_path)
    if mapped:
        write_models(recs, st.output_dir)
    return None


def _log_check(check: ModelCheck) -> None:
    logger.info("silhouette model check: %d consistent, %d misplaced cameras",
                len(check.group), len(check.misplaced))


def _repair_rounds(recs: Models, check: ModelCheck, st: _Rounds
                   ) -> tuple[Models, ModelCheck, ModelCheck | None]:
    """Up to ``conf.max_rounds - 1`` rounds while cameras are misplaced: few (fox: a weak
    camera off) are placed by resection first, since deleting their supporting pairs can
    leave them unregistered; many (the views of one side of a symmetric object) are placed
    as whole sub-models; otherwise, or when that fails, their supporting pairs are deleted.
    Returns (models, check, the check whose resection was tried and failed, or None)."""
    conf = st.conf
    resected: ModelCheck | None = None
    for _ in range(conf.max_rounds - 1):
        if not check.misplaced:
            break
        if len(check.misplaced) <= conf.warm_start_max_fraction * recs[0].num_reg_images():
            recs, new_check = _register_remaining(recs, check, st)
            if new_check is not check:
                check = new_check
                break
            resected = check
        elif conf.place_clusters:
            recs, new_check = _place_clusters(recs, check, st)
            if new_check is not check:
                check = new_check
                _log_check(check)
                continue
        result = _delete_supporting(recs, check, st)
        if result is None:
            break
        recs, check = result
    return recs, check, resected


def _delete_supporting(recs: Models, check: ModelCheck, st: _Rounds
                       ) -> tuple[Models, ModelCheck] | None:
    """Delete the verified pairs that support the misplaced cameras (:func:`supporting_pairs`)
    and map again; kept when the consistent group grows. None: nothing to delete, or the
    round did not help (pairs written back)."""
    pairs = supporting_pairs(recs[0], st.database_path, set(check.group),
                             set(check.misplaced), st.conf, st.masks)
    if not pairs:
        logger.info("silhouette model check: no verified pair supports the misplaced "
                    "cameras; keeping the model")
        return None
    saved = read_database(st.database_path).two_view_geometries
    edits = PairEdits(remove={p: saved[p] for p in pairs})
    logger.info("silhouette model check: %d misplaced cameras, deleted %d supporting "
                "pairs, mapping again", len(check.misplaced), len(pairs))
    start = warm_start_model(recs[0], set(check.misplaced), st.mapper, st.conf)
    result = _try_round(st, recs, edits, st.mapping(start),
                        lambda new, c: len(c.group) > len(check.group),
                        attempts=1 + st.conf.retries)
    if result is None:
        return None
    st.info["deleted_pairs"] += len(pairs)
    st.deleted.update(edits.remove)
    _log_check(result[1])
    return result


def _final_polish(recs: Models, st: _Rounds, options: MappingConfig) -> None:
    """The observation filter and re-triangulation of ``options`` on the returned model
    (the rounds' models were adjusted, and GLOMAP's re-triangulated, without them)."""
    if options.final_ba if st.mapper == "incremental" else options.global_retriangulate:
        filter_and_adjust(recs[0], options, st.image_dir)
        if options.final_retriangulate:
            recs[0] = retriangulate(recs[0], st.database_path, options, st.image_dir)
        write_models(recs, st.output_dir)


def _camera_of(name: str, rec: pycolmap.Reconstruction, contents: DatabaseContents
               ) -> pycolmap.Camera:
    """The camera of image ``name``: the model's when it has it (refined), else the
    database's."""
    cam = contents.cameras[name]
    return rec.cameras[cam.camera_id] if cam.camera_id in rec.cameras else cam


def _sort_by_resection(remaining: list[str], rec: pycolmap.Reconstruction, group: set[str],
                       contents: DatabaseContents, candidates: Geometries, st: _Rounds
                       ) -> tuple[PairEdits, list[str]]:
    """For each image of ``remaining``: resect it against ``group`` (:func:`resect_image`);
    with a pose, its deleted pairs that agree are written back and its kept pairs that
    contradict are deleted; without any hypothesis (too few correspondences), its deleted
    pairs to the group whose own F passes the pair-level tangency test are written back.
    Returns (the pair edits, the resected images)."""
    conf, outlines, deleted = st.conf, st.outlines, st.deleted
    edits = PairEdits()
    cache: dict[str, np.ndarray] = {}
    resected: list[str] = []
    for name in remaining:
        r = resect_image(name, rec, group, contents.keypoints, candidates,
                         _camera_of(name, rec, contents), outlines, conf, cache)
        if r.pose is not None:
            resected.append(name)
            edits.back.update({p: deleted[p] for p in r.agree if p in deleted})
            edits.remove.update({p: candidates[p] for p in r.contradict if p not in deleted})
        elif r.num_hypotheses == 0:
            for (a, b), tvg in deleted.items():
                if name not in (a, b) or (a not in group and b not in group):
                    continue
                o0, o1 = outlines.get(a), outlines.get(b)
                if o0 is not None and o1 is not None and tangency_errors(
                    np.asarray(tvg.F, dtype=np.float64), o0, o1, conf.pair_max_error_px
                ).consistent:
                    edits.back[(a, b)] = tvg
    return edits, resected


def _register_remaining(recs: Models, check: ModelCheck, st: _Rounds
                        ) -> tuple[Models, ModelCheck]:
    """Choose the verified pairs of the images outside the consistent group (left out of
    the model, or misplaced) by where their own correspondences place them
    (:func:`_sort_by_resection`), then insert the resected images at their poses
    (``conf.insert_resected``, :func:`_grow_by_resection`) or, when that does not help,
    map again; kept when the consistent group is larger and has no misplaced camera.

    A camera on a symmetric view can lose its true pairs with the ghost pairs of its
    partners, and a weakly matched one be registered early on a few wrong tracks. With
    misplaced cameras the mapping starts from the model without them when they are few
    (:func:`warm_start_model`); images only left out are mapped from scratch unless
    ``conf.warm_start_restore``.
    """
    conf = st.conf
    contents = read_database(st.database_path)
    rec, group = recs[0], set(check.group)
    remaining = sorted(n for n in contents.image_ids if n not in group)
    if not remaining:
        return recs, check
    edits, resected = _sort_by_resection(remaining, rec, group, contents,
                                         st.candidates(contents), st)
    if not edits.back and not edits.remove and not check.misplaced:
        return recs, check
    if resected and conf.insert_resected:
        new_recs, new_check = _grow_by_resection(recs, check, st)
        if new_check is not check:
            return new_recs, new_check
    logger.info("silhouette model check: %d of %d images outside the consistent group "
                "placed by resection; restored %d pairs, deleted %d contradicting pairs, "
                "mapping again", len(resected), len(remaining), len(edits.back),
                len(edits.remove))
    misplaced = set(check.misplaced)
    start = (warm_start_model(rec, misplaced, st.mapper, conf)
             if misplaced or conf.warm_start_restore else None)
    result = _try_round(st, recs, edits, st.mapping(start),
                        lambda new, c: not c.misplaced and len(c.group) > len(check.group),
                        attempts=1 + conf.retries)
    if result is None:
        return recs, check
    st.info["restored_pairs"] = len(edits.back)
    st.info["deleted_pairs"] += len(edits.remove)
    return result


def _place_clusters(recs: Models, check: ModelCheck, st: _Rounds
                    ) -> tuple[Models, ModelCheck]:
    """Map the images outside the consistent group alone, place each sub-model into the
    model (:func:`place_cluster`) and insert the placed cameras (:func:`_insert_and_check`)."""
    contents = read_database(st.database_path)
    rec, group = recs[0], set(check.group)
    rest = sorted(n for n in contents.image_ids if n not in group)
    if len(rest) < 2:
        return recs, check
    candidates = st.candidates(contents)
    poses: dict[str, Pose] = {}
    for sub in map_subset(st.database_path, st.image_dir, rest, st.options):
        if sub.num_reg_images() < 2:
            continue
        poses.update(_place_split(sub, rec, group, candidates, st).poses)
    if not poses:
        return recs, check
    # the misplaced cameras that were not placed leave the model (resection may place them)
    return _insert_and_check(recs, check, poses, contents, candidates, st,
                             drop=set(check.misplaced) - set(poses))


def _place_split(sub: pycolmap.Reconstruction, rec: pycolmap.Reconstruction, group: set[str],
                 candidates: Geometries, st: _Rounds,
                 what: str = "outside the group") -> ClusterPlacement:
    """:func:`place_cluster`; when no similarity places the sub-model whole, its own
    consistent group alone (``conf.cluster_split``)."""
    conf = st.conf
    placed = place_cluster(sub, rec, group, candidates, st.outlines, conf)
    _log_placement(sub.num_reg_images(), placed, f" {what}")
    if not placed.poses and conf.cluster_split:
        # the sub-model can hold cameras mirrored against its own majority, which no
        # similarity fits: place its consistent group alone
        inner = check_model(sub, st.masks, conf)
        if inner.misplaced and len(inner.group) >= 2:
            placed = place_cluster(without_images(sub, set(inner.misplaced)), rec, group,
                                   candidates, st.outlines, conf)
            _log_placement(len(inner.group), placed,
                           f" {what} (its consistent group; {len(inner.misplaced)} left out)")
    return placed


def _place_other_models(recs: Models, check: ModelCheck, st: _Rounds
                        ) -> tuple[Models, ModelCheck]:
    """Place the cameras of the mapper's other models that the largest lacks into it
    (:func:`_place_split`, each model as a whole) and insert them
    (:func:`_insert_and_check`)."""
    contents = read_database(st.database_path)
    rec, group = recs[0], set(check.group)
    registered = {im.name for im in rec.images.values() if im.has_pose}
    candidates = st.candidates(contents)
    poses: dict[str, Pose] = {}
    for k, sub in enumerate(recs[1:], start=1):
        new = {im.name for im in sub.images.values() if im.has_pose} - registered - set(poses)
        if not new or sub.num_reg_images() < 2:
            continue
        placed = _place_split(sub, rec, group, candidates, st,
                              f"of model {k} ({len(new)} not in the largest)")
        poses.update({n: p for n, p in placed.poses.items() if n in new})
    if not poses:
        return recs, check
    return _insert_and_check(recs, check, poses, contents, candidates, st)


def _log_placement(num_images: int, placed: ClusterPlacement, what: str = "") -> None:
    """One log line for what :func:`place_cluster` did with a sub-model."""
    logger.info("silhouette model check: sub-model of %d images%s: %s", num_images, what,
                f"placed (agreement {placed.agreement:.2f}, {placed.num_inliers} of "
                f"{placed.num_correspondences} 3D-3D inliers, similarity "
                f"{placed.num_hypotheses})" if placed.poses else
                f"not placed ({placed.num_correspondences} 3D-3D correspondences, "
                f"{placed.num_hypotheses} similarities rejected)")


def _sort_by_poses(new: pycolmap.Reconstruction, poses: dict[str, Pose],
                   contents: DatabaseContents, candidates: Geometries, st: _Rounds
                   ) -> PairEdits:
    """The verified pairs between the images ``poses`` and the other registered images of
    ``new``, sorted by the new poses: a kept pair with under ``conf.support_fraction`` of
    its inliers on the epipolar lines is deleted, a deleted one with
    ``conf.pair_agree_fraction`` written back."""
    conf = st.conf
    registered = {im.name: im for im in new.images.values() if im.has_pose}
    edits = PairEdits()
    for (a, b), tvg in candidates.items():
        if (a in poses) == (b in poses) or a not in registered or b not in registered:
            continue
        share = epipolar_share(new, registered[a], registered[b], contents.keypoints, tvg,
                               conf.support_px)
        if (a, b) in st.deleted:
            if share >= conf.pair_agree_fraction:
                edits.back[(a, b)] = tvg
        elif share < conf.support_fraction:
            edits.remove[(a, b)] = tvg
    return edits


def _insert_and_check(
    recs: Models,
    check: ModelCheck,
    poses: dict[str, Pose],
    contents: DatabaseContents,
    candidates: Geometries,
    st: _Rounds,
    drop: Collection[str] = frozenset(),
) -> tuple[Models, ModelCheck]:
    """Register images at ``poses`` in the largest model (:func:`insert_poses`; the images
    ``drop`` leave it), sort their pairs by the new poses (:func:`_sort_by_poses`),
    triangulate and adjust (:func:`sadnet_sfm.sfm.mapping.retriangulate`). Kept when the
    consistent group grows and no more cameras are misplaced. No mapper is run: it would
    register the images again by its own resection, through the ghost tracks."""
    new = insert_poses(recs[0], poses, contents.cameras, contents.image_ids,
                       contents.keypoints, drop)
    edits = _sort_by_poses(new, poses, contents, candidates, st)
    result = _try_round(
        st, recs, edits,
        lambda _: [retriangulate(new, st.database_path, st.options, st.image_dir), *recs[1:]],
        lambda _, c: (len(c.group) > len(check.group)
                      and len(c.misplaced) <= len(check.misplaced)),
        mapped=False, action="triangulating the placed cameras",
        rollback=f"silhouette model check: inserting {len(poses)} placed cameras did not "
                 "help")
    if result is None:
        return recs, check
    logger.info("silhouette model check: inserted %d cameras at their placed poses; "
                "deleted %d contradicting pairs, restored %d", len(poses),
                len(edits.remove), len(edits.back))
    for p in edits.back:
        st.deleted.pop(p, None)
    st.deleted.update(edits.remove)
    st.info["deleted_pairs"] += len(edits.remove)
    st.info["restored_pairs"] += len(edits.back)
    st.info["inserted"] = st.info.get("inserted", 0) + len(poses)
    return result


def _grow_by_resection(recs: Models, check: ModelCheck, st: _Rounds
                       ) -> tuple[Models, ModelCheck]:
    """Insert the images outside the consistent group one at a time, each time the one
    whose resection (:func:`resect_image`) fits the silhouettes best (then the one with the
    most correspondences), resecting the others again against the grown model
    (:func:`_insert_and_check`). A view whose silhouette is symmetric fits its mirrored
    pose as well; resected after its neighbours its true pairs dominate."""
    contents = read_database(st.database_path)  # its keypoints and cameras do not change
    candidates = st.candidates(contents)  # nor does this union (see _Rounds.candidates)
    failed: set[str] = set()
    while True:
        rec, group = recs[0], set(check.group)
        best: tuple[tuple[float, int], str, Resection] | None = None
        cache: dict[str, np.ndarray] = {}
        for name in sorted(n for n in contents.image_ids if n not in group and n not in failed):
            r = resect_image(name, rec, group, contents.keypoints, candidates,
                             _camera_of(name, rec, contents), st.outlines, st.conf, cache)
            score = (round(r.agreement, 2), r.num_correspondences)
            if r.pose is not None and (best is None or score > best[0]):
                best = (score, name, r)
        if best is None:
            return recs, check
        _, name, r = best
        new_recs, new_check = _insert_and_check(recs, check, {name: r.pose}, contents,
                                                candidates, st)
        if new_check is check:
            failed.add(name)
        recs, check = new_recs, new_check


def _recheck_support(recs: Models, check: ModelCheck, st: _Rounds
                     ) -> tuple[Models, ModelCheck]:
    """``ModelCheckConfig.recheck_support``: take the weakly supported cameras
    (:func:`pair_support`, :func:`weakly_supported`) out of the largest model, write their
    deleted pairs back and let the incremental mapper register them into the rest. Kept
    when it registers at least as many images, its consistent group is not smaller and it
    has no more misplaced cameras."""
    contents = read_database(st.database_path)
    rec = recs[0]
    support = pair_support(rec, contents.keypoints, st.candidates(contents), st.conf)
    weak = weakly_supported(support, st.conf)
    if not weak:
        return recs, check
    edits = PairEdits(back={p: g for p, g in st.deleted.items() if (p[0] in weak or p[1] in weak)
                            and p not in contents.two_view_geometries})
    logger.info("support check: %d weakly supported cameras (%s: pairs agreeing / judged "
                "%s); restored %d of their pairs, registering them again (incremental)",
                len(weak), ", ".join(weak),
                ", ".join(f"{support[n][1]}/{support[n][0]}" for n in weak), len(edits.back))
    result = _try_round(
        st, recs, edits, st.mapping(without_images(rec, weak), "incremental"),
        lambda new, c: (new[0].num_reg_images() >= rec.num_reg_images()
                        and len(c.group) >= len(check.group)
                        and len(c.misplaced) <= len(check.misplaced)),
        what="support check", action="mapping")
    if result is None:
        return recs, check
    new, new_check = result
    for p in edits.back:
        st.deleted.pop(p, None)
    st.info["restored_pairs"] += len(edits.back)
    st.info["reregistered"] = weak
    logger.info("support check: %d registered, %d consistent, %d misplaced cameras",
                new[0].num_reg_images(), len(new_check.group), len(new_check.misplaced))
    return result


def _reseeded(options: MappingConfig, attempt: int) -> MappingConfig:
    """``options`` with its random seed moved by ``attempt`` (a retry of a mapping round)."""
    if attempt and options.random_seed >= 0:
        return dataclasses.replace(options, random_seed=options.random_seed + attempt)
    return options


def _delete_pairs(database_path: Path, pairs: Collection[Pair]) -> None:
    if not pairs:
        return
    with pycolmap.Database.open(database_path) as db:
        ids = {im.name: int(im.image_id) for im in db.read_all_images()}
        for a, b in pairs:
            db.delete_two_view_geometry(ids[a], ids[b])


def warm_start_model(
    rec: pycolmap.Reconstruction, drop: set[str], mapper: str, conf: ModelCheckConfig
) -> pycolmap.Reconstruction | None:
    """A copy of ``rec`` without the images ``drop`` (their frames deregistered) as the
    start of a re-mapping round; None (map from scratch) unless the mapper is incremental
    and ``drop`` is small enough (``conf.warm_start_max_fraction``)."""
    n_reg = rec.num_reg_images()
    if mapper != "incremental" or conf.warm_start_max_fraction < 0 or (
        drop and len(drop) > conf.warm_start_max_fraction * n_reg
    ):
        return None
    return without_images(rec, drop)
