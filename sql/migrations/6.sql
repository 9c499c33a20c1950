-- cd_ schema version 5 -> 6: a probed pair keeps its map-side mask (the map image's segments its
-- probe's votes say changed), which judges the observations of a SIFT view no keypoint stands for.
ALTER TABLE cd_probes ADD COLUMN mask BLOB;
