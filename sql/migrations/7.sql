-- cd_ schema version 6 -> 7: the SIFT view's own points, triangulated from its keypoints that
-- stand for no observation of the model (a map of other features: their votes judge its points
-- around them).
CREATE TABLE IF NOT EXISTS cd_view_points (
    view_point_id INTEGER PRIMARY KEY NOT NULL,  -- its 3D point in the view model: view_point_ids_from + this
    x             REAL    NOT NULL,  -- world position, the model's frame
    y             REAL    NOT NULL,
    z             REAL    NOT NULL,
    observations  BLOB    NOT NULL   -- int32 (n, 2): (image_id, keypoint row of cd_map_features)
);
