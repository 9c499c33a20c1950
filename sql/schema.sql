-- colmap_cd tables, kept inside the workspace's COLMAP database.db.
-- Names and key columns are a contract other tools read (docs/tables.md); columns may be
-- added in later schema versions, through a migration in sql/migrations/.
-- image_id and point3D_id refer to COLMAP's images table and the workspace's input model.
-- Executed as one script inside a transaction by colmap_cd/store.py.

CREATE TABLE IF NOT EXISTS cd_meta (
    key   TEXT PRIMARY KEY NOT NULL,
    value TEXT NOT NULL
);

-- One row per ingested query image; the image itself is a row of COLMAP's images table.
CREATE TABLE IF NOT EXISTS cd_queries (
    image_id  INTEGER PRIMARY KEY NOT NULL REFERENCES images(image_id),
    batch     TEXT    NOT NULL,
    qw REAL NOT NULL, qx REAL NOT NULL, qy REAL NOT NULL, qz REAL NOT NULL,  -- VPS cam_from_world
    tx REAL NOT NULL, ty REAL NOT NULL, tz REAL NOT NULL,
    added_at  TEXT    NOT NULL, -- ISO 8601, UTC
    image_dir TEXT    NOT NULL  -- absolute folder the query's name is relative to
);
CREATE INDEX IF NOT EXISTS cd_queries_batch ON cd_queries(batch);

CREATE TABLE IF NOT EXISTS cd_pairs (
    pair_id         INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    query_image_id  INTEGER NOT NULL REFERENCES images(image_id),
    map_image_id    INTEGER NOT NULL REFERENCES images(image_id),
    distance_m      REAL    NOT NULL,
    angle_rad       REAL    NOT NULL,
    status          TEXT    NOT NULL CHECK (status IN ('selected', 'aligned', 'rejected', 'detected')),
    reason          TEXT,
    UNIQUE (query_image_id, map_image_id)
);
CREATE INDEX IF NOT EXISTS cd_pairs_map ON cd_pairs(map_image_id);

CREATE TABLE IF NOT EXISTS cd_alignments (
    pair_id      INTEGER PRIMARY KEY NOT NULL REFERENCES cd_pairs(pair_id),
    model        TEXT    NOT NULL CHECK (model IN ('5dof', '8dof')),
    H            BLOB    NOT NULL,  -- 3x3 float64 row-major, query pixels -> map pixels
    num_matches  INTEGER NOT NULL,  -- mutual ratio-test matches
    num_inliers  INTEGER NOT NULL,  -- of the chosen model
    sigma_x      REAL,              -- standard deviation of the inliers' map x, y (pixels)
    sigma_y      REAL,
    rmse_px      REAL,              -- RMS transfer error of the inliers
    num_epipolar         INTEGER,   -- matches kept by the epipolar filter
    num_inliers_initial  INTEGER,   -- 5-DOF inliers before refinement (8-DOF: as found)
    inliers_5dof         INTEGER,   -- each model's inliers, when it ran
    inliers_8dof         INTEGER
);

CREATE TABLE IF NOT EXISTS cd_pair_masks (
    pair_id           INTEGER NOT NULL REFERENCES cd_pairs(pair_id),
    side              TEXT    NOT NULL CHECK (side IN ('map', 'query')),
    mask              BLOB    NOT NULL,  -- PNG, uint8 0/255, the image's full size
    changed_fraction  REAL    NOT NULL,
    PRIMARY KEY (pair_id, side)
);

CREATE TABLE IF NOT EXISTS cd_feature_votes (
    pair_id      INTEGER NOT NULL REFERENCES cd_pairs(pair_id),
    point2D_idx  INTEGER NOT NULL,  -- map image keypoint index
    state        TEXT    NOT NULL CHECK (state IN ('changed', 'unchanged', 'ignored')),
    reason       TEXT,
    in_mask      INTEGER,  -- 1 when the pair's map-side mask (a rejected pair's: its probe's) covers the keypoint
    PRIMARY KEY (pair_id, point2D_idx)
);

-- Rejected pairs whose map keypoints were tested by the query's VPS pose (detect, pose_probe.py);
-- their votes are in cd_feature_votes.
CREATE TABLE IF NOT EXISTS cd_probes (
    pair_id         INTEGER PRIMARY KEY NOT NULL REFERENCES cd_pairs(pair_id),
    num_candidates  INTEGER NOT NULL,  -- map keypoints tested
    num_matched     INTEGER NOT NULL,  -- descriptor matches that corrected the pose (0: not corrected)
    offset_x        REAL    NOT NULL,  -- the correction, query pixels
    offset_y        REAL    NOT NULL,
    mask            BLOB               -- PNG, uint8 0/255, map photo size: the probe's changed segments
                                       -- (NULL: too few candidates for a mask, or written before schema 6)
);

CREATE TABLE IF NOT EXISTS cd_master_masks (
    map_image_id  INTEGER PRIMARY KEY NOT NULL REFERENCES images(image_id),
    num_pairs     INTEGER NOT NULL,  -- detected pairs averaged
    mean_mask     BLOB    NOT NULL,  -- PNG, uint8 0-255: mean of the pairs' map-side masks
    binary_mask   BLOB    NOT NULL,  -- PNG, uint8 0/255: mean_mask >= threshold
    mean_query    BLOB,              -- JPEG, BGR: mean of the pairs' query images warped onto the map image
    threshold     REAL,              -- of the mean, in [0, 1]
    support_mask  BLOB               -- PNG, uint8 0/255: where enough pairs cover the image for the mean to count
);

CREATE TABLE IF NOT EXISTS cd_global_descriptors (
    image_id    INTEGER PRIMARY KEY NOT NULL REFERENCES images(image_id),
    backend     TEXT    NOT NULL,  -- the backend and its options or model hash (cd_retrieval_models)
    dim         INTEGER NOT NULL,
    descriptor  BLOB    NOT NULL   -- float32, dim values, L2-normalised
);

-- What a global descriptor backend learned from the map (VLAD: codebook and PCA-whitening),
-- so that later images (queries to localise) are described the same way.
CREATE TABLE IF NOT EXISTS cd_retrieval_models (
    backend     TEXT    PRIMARY KEY NOT NULL,
    model       BLOB    NOT NULL,  -- numpy .npz of float arrays (no pickles)
    num_images  INTEGER NOT NULL,  -- map images it was trained on
    created_at  TEXT    NOT NULL
);

CREATE TABLE IF NOT EXISTS cd_observation_changes (
    image_id     INTEGER NOT NULL REFERENCES images(image_id),
    point2D_idx  INTEGER NOT NULL,
    point3D_id   INTEGER NOT NULL,
    source       TEXT    NOT NULL CHECK (source IN ('direct', 'indirect')),
    evidence     REAL,     -- direct: the mean mask at the keypoint (0-1); indirect: distance (m)
                           -- to the nearest changed point of the master image
    master_image_id  INTEGER,  -- the master image the change was seen in (direct: this image)
    PRIMARY KEY (image_id, point2D_idx)
);
CREATE INDEX IF NOT EXISTS cd_observation_changes_point ON cd_observation_changes(point3D_id);

CREATE TABLE IF NOT EXISTS cd_point_changes (
    point3D_id     INTEGER PRIMARY KEY NOT NULL,
    changed        INTEGER NOT NULL CHECK (changed IN (0, 1)),  -- state = 'changed'
    source         TEXT,     -- direct, indirect: a master mask marked one of its observations; pairs otherwise
    votes_changed  INTEGER NOT NULL,
    votes_total    INTEGER NOT NULL,  -- judged votes (changed or unchanged) of the batches counted
    state          TEXT,     -- changed, unchanged or unknown (too little evidence)
    log_odds       REAL,     -- fused log-odds of changed against unchanged, prior included
    confidence     REAL      -- P(changed) = 1 / (1 + exp(-log_odds))
);

-- Each batch's fused contribution to a 3D point (evidence), so states can be recomputed without a batch.
CREATE TABLE IF NOT EXISTS cd_point_evidence (
    point3D_id       INTEGER NOT NULL,
    batch            TEXT    NOT NULL,
    log_odds         REAL    NOT NULL,  -- this batch's votes, capped (before it is combined with the older batches)
    votes_changed    INTEGER NOT NULL,
    votes_unchanged  INTEGER NOT NULL,
    PRIMARY KEY (point3D_id, batch)
);

CREATE TABLE IF NOT EXISTS cd_runs (
    run_id       INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    stage        TEXT    NOT NULL,
    options      TEXT    NOT NULL,  -- JSON
    started_at   TEXT    NOT NULL,
    finished_at  TEXT,
    status       TEXT    NOT NULL CHECK (status IN ('running', 'finished', 'failed')),
    counts       TEXT               -- JSON
);

-- Map releases (releases.py): each version a delta from its parent (0: the workspace's model).
CREATE TABLE IF NOT EXISTS cd_releases (
    version      INTEGER PRIMARY KEY NOT NULL,
    parent       INTEGER NOT NULL,  -- the version it was computed against
    created_at   TEXT    NOT NULL,
    status       TEXT    NOT NULL CHECK (status IN ('released', 'withdrawn')),  -- withdrawn: by a rollback
    manifest     TEXT    NOT NULL,  -- JSON: batches, runs, options, counts, checksums
    changelog    TEXT    NOT NULL   -- JSON: against the parent
);

-- The records a version changes against its parent (model_records.py): a text model line per key.
CREATE TABLE IF NOT EXISTS cd_release_changes (
    version  INTEGER NOT NULL REFERENCES cd_releases(version),
    file     TEXT    NOT NULL,  -- cameras, rigs, frames, images, points3D
    key      INTEGER NOT NULL,  -- its id
    kind     TEXT    NOT NULL CHECK (kind IN ('remove', 'set', 'point_ids')),
    payload  BLOB,              -- zlib: the record (set), "idx:point3D_id ..." (point_ids); NULL (remove)
    PRIMARY KEY (version, file, key)
);

-- The SIFT view of a map whose own features are not SIFT as queries are described (init,
-- sift_view.py): per registered map image, SIFT extracted with the map's options, each keypoint
-- tied to the model's observation it stands for. Empty: the map's own features are the view.
CREATE TABLE IF NOT EXISTS cd_map_features (
    image_id     INTEGER PRIMARY KEY NOT NULL REFERENCES images(image_id),
    rows         INTEGER NOT NULL,  -- keypoints
    keypoints    BLOB    NOT NULL,  -- float32 (rows, 6), COLMAP's layout (x, y, a11, a12, a21, a22)
    descriptors  BLOB    NOT NULL,  -- uint8 (rows, 128), COLMAP's SIFT
    point2D_idx  BLOB    NOT NULL   -- int32 (rows,): the model's point2D of this image it stands for, -1 none
);

-- The SIFT view's own points (init, sift_view.py): its keypoints that stand for no observation of
-- the model, matched between co-visible map images and triangulated with the model's poses. Judged
-- by detect like the model's points; evidence reads them as neighbours and reports only the model's.
CREATE TABLE IF NOT EXISTS cd_view_points (
    view_point_id INTEGER PRIMARY KEY NOT NULL,  -- its 3D point in the view model: view_point_ids_from + this
    x             REAL    NOT NULL,  -- world position, the model's frame
    y             REAL    NOT NULL,
    z             REAL    NOT NULL,
    observations  BLOB    NOT NULL   -- int32 (n, 2): (image_id, keypoint row of cd_map_features)
);
