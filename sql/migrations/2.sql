-- cd_ schema version 1 -> 2: master masks keep the mean aligned query, their threshold and support,
-- observation changes name their master image, and retrieval models are stored.
ALTER TABLE cd_master_masks ADD COLUMN mean_query BLOB;
ALTER TABLE cd_master_masks ADD COLUMN threshold REAL;
ALTER TABLE cd_master_masks ADD COLUMN support_mask BLOB;
ALTER TABLE cd_observation_changes ADD COLUMN master_image_id INTEGER;
CREATE TABLE IF NOT EXISTS cd_retrieval_models (
    backend     TEXT    PRIMARY KEY NOT NULL,
    model       BLOB    NOT NULL,
    num_images  INTEGER NOT NULL,
    created_at  TEXT    NOT NULL
);
