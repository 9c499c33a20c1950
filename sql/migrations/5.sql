-- cd_ schema version 4 -> 5: the SIFT view of a map whose own features are not SIFT (an hloc
-- map, a model folder without a database, other keypoints), tied to the model's observations.
CREATE TABLE IF NOT EXISTS cd_map_features (
    image_id     INTEGER PRIMARY KEY NOT NULL REFERENCES images(image_id),
    rows         INTEGER NOT NULL,
    keypoints    BLOB    NOT NULL,
    descriptors  BLOB    NOT NULL,
    point2D_idx  BLOB    NOT NULL
);
