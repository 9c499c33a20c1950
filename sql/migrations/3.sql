-- cd_ schema version 2 -> 3: point evidence from every pair. Votes say whether the pair's
-- map-side mask covers them; rejected pairs probed by their VPS pose are recorded; 3D points get
-- a state, log-odds and confidence from the fused votes, kept per batch.
ALTER TABLE cd_feature_votes ADD COLUMN in_mask INTEGER;
ALTER TABLE cd_point_changes ADD COLUMN state TEXT;
ALTER TABLE cd_point_changes ADD COLUMN log_odds REAL;
ALTER TABLE cd_point_changes ADD COLUMN confidence REAL;
CREATE TABLE IF NOT EXISTS cd_probes (
    pair_id         INTEGER PRIMARY KEY NOT NULL REFERENCES cd_pairs(pair_id),
    num_candidates  INTEGER NOT NULL,
    num_matched     INTEGER NOT NULL,
    offset_x        REAL    NOT NULL,
    offset_y        REAL    NOT NULL
);
CREATE TABLE IF NOT EXISTS cd_point_evidence (
    point3D_id       INTEGER NOT NULL,
    batch            TEXT    NOT NULL,
    log_odds         REAL    NOT NULL,
    votes_changed    INTEGER NOT NULL,
    votes_unchanged  INTEGER NOT NULL,
    PRIMARY KEY (point3D_id, batch)
);
