"""The image-pair kernel: matching, homographies, the change test of a pair and its masks,
segmentation, lenses and working sizes. Functions on arrays: nothing here imports the
workspace, the database or a stage (tests/test_layers.py holds it to that)."""
