"""The same photos give the same cameras at any thread count (``SfmConf.repeatable``).

COLMAP's results depend on thread timing in three places, measured on the HoloLens video (20 frames):
  1. feature extraction writes images to the database in the order its threads finish, so on two
     threads the image ids (and the cameras', frames' and rigs') come out in another order each run
     (frames 10/11, 12/13, 14/15 swapped); the mapper's choices (first pair, next image) follow the ids;
  2. geometric verification draws RANSAC samples from a per-thread generator, so which pair a thread
     verifies changes its inliers (24418 / 24369 / 24476 inliers in three runs on one database);
  3. bundle adjustment above COLMAP's 50000 residuals sums in thread order (Ceres), and mapping on a
     weak-parallax video is chaotic: one run of the self-calibrated start on two threads ended at
     0.85 px, the next three at 0.64 px, on one database.
A CI run on two threads kept a HoloLens model with 9 frames at 0.58x depth where the one-thread run is
right. The fixes: (1) :func:`ids_in_name_order` after extraction; (2) a fixed RANSAC seed per pair
(:func:`seeded_verification`), which makes verification the same at 1 and 2 threads; (3) mapping and
its adjustments on one thread up to SINGLE_THREAD_IMAGES images (:func:`mapping_threads`): below
50000 residuals COLMAP solves on one thread anyway, and every focal start of a video maps at most
that many frames (:data:`.mapping.START_IMAGES`).
"""

from __future__ import annotations

import sqlite3

SINGLE_THREAD_IMAGES = 40
"""Most images mapped on one thread when repeatable: the focal starts' own cap (mapping.START_IMAGES),
so a video's search for its structure never depends on thread timing; larger photo sets keep every
thread (wide baselines reach one structure from any start; only the last digits may differ)."""


def mapping_threads(num_threads: int, n_images: int, repeatable: bool) -> int:
    """COLMAP threads for mapping ``n_images`` images."""
    return 1 if repeatable and n_images <= SINGLE_THREAD_IMAGES else num_threads


def seeded_verification(seed: int):
    """COLMAP's two-view geometry options with RANSAC seeded per image pair: verification then no
    longer depends on which thread took which pair."""
    import pycolmap

    v = pycolmap.TwoViewGeometryOptions()
    v.ransac.random_seed = seed
    return v


def ids_in_name_order(database: str) -> bool:
    """Renumber a fresh database's images (1..n in file-name order), and its cameras, frames, rigs and
    pose priors in the order of their first image, as one thread would have written them. Only before
    matching: pair ids are built from image ids. Returns whether anything moved."""
    import pycolmap

    camera = int(pycolmap.SensorType.CAMERA.value)
    con = sqlite3.connect(database)
    try:
        if con.execute("SELECT COUNT(*) FROM matches").fetchone()[0] or \
                con.execute("SELECT COUNT(*) FROM two_view_geometries").fetchone()[0]:
            raise ValueError(f"{database}: already matched; image ids can only be renumbered before matching")
        rows = con.execute("SELECT image_id, name, camera_id FROM images ORDER BY name").fetchall()
        img = {old: new for new, (old, _, _) in enumerate(rows, 1)}
        cam = _first_seen([c for _, _, c in rows],
                          [r[0] for r in con.execute("SELECT camera_id FROM cameras")])
        data = con.execute("SELECT frame_id, data_id, sensor_id, sensor_type FROM frame_data").fetchall()
        first = {}
        for f, d, _, t in data:
            if t == camera and d in img:
                first[f] = min(first.get(f, len(img) + 1), img[d])
        frame = _first_seen(sorted(first, key=first.get),
                            [r[0] for r in con.execute("SELECT frame_id FROM frames")])
        frames = con.execute("SELECT frame_id, rig_id FROM frames").fetchall()
        rig_of = dict(frames)
        rig = _first_seen([rig_of[f] for f in sorted(rig_of, key=frame.get)],
                          [r[0] for r in con.execute("SELECT rig_id FROM rigs")])
        moved = any(k != v for m in (img, cam, frame, rig) for k, v in m.items())
        if not moved:
            return False

        def sensor(s, t):  # a camera id where the sensor is a camera
            return cam.get(s, s) if t == camera else s

        with con:
            _rewrite(con, "cameras", "camera_id", lambda r: {**r, "camera_id": cam[r["camera_id"]]})
            _rewrite(con, "rigs", "rig_id", lambda r: {
                **r, "rig_id": rig[r["rig_id"]],
                "ref_sensor_id": sensor(r["ref_sensor_id"], r["ref_sensor_type"])})
            _rewrite(con, "rig_sensors", "rig_id", lambda r: {
                **r, "rig_id": rig[r["rig_id"]], "sensor_id": sensor(r["sensor_id"], r["sensor_type"])})
            _rewrite(con, "frames", "frame_id", lambda r: {**r, "frame_id": frame[r["frame_id"]],
                                                           "rig_id": rig[r["rig_id"]]})
            _rewrite(con, "frame_data", "frame_id", lambda r: {
                **r, "frame_id": frame[r["frame_id"]],
                "data_id": (img.get(r["data_id"], r["data_id"]) if r["sensor_type"] == camera
                            else r["data_id"]),
                "sensor_id": sensor(r["sensor_id"], r["sensor_type"])})
            _rewrite(con, "images", "image_id", lambda r: {**r, "image_id": img[r["image_id"]],
                                                           "camera_id": cam[r["camera_id"]]})
            for table in ("keypoints", "descriptors"):
                _rewrite(con, table, "image_id", lambda r: {**r, "image_id": img[r["image_id"]]})
            _rewrite(con, "pose_priors", "corr_data_id", lambda r: {
                **r, "corr_data_id": img.get(r["corr_data_id"], r["corr_data_id"])
                if r["corr_sensor_type"] == camera else r["corr_data_id"],
                "corr_sensor_id": sensor(r["corr_sensor_id"], r["corr_sensor_type"])})
        return True
    finally:
        con.close()


def _first_seen(order: list, all_ids: list) -> dict:
    """old id -> new id (1..n): in ``order`` of first appearance, then the ids nothing refers to,
    ascending."""
    out: dict = {}
    for i in [*order, *sorted(all_ids)]:
        out.setdefault(i, len(out) + 1)
    return out


def _rewrite(con: sqlite3.Connection, table: str, order_by: str, change) -> None:
    """Every row of ``table`` replaced by ``change(row as dict)`` (all rows deleted first, so new
    primary keys never collide with old ones), written back in ``order_by`` order."""
    cur = con.execute(f"SELECT * FROM {table}")
    cols = [d[0] for d in cur.description]
    rows = [change(dict(zip(cols, r))) for r in cur.fetchall()]
    con.execute(f"DELETE FROM {table}")
    rows.sort(key=lambda r: r[order_by])
    con.executemany(f"INSERT INTO {table} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                    [tuple(r[c] for c in cols) for r in rows])
