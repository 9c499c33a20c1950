"""COLMAP's side of a workspace: its folders and lock, model files and their headers, filtered
models written atomically, and SIFT extracted as the map was."""
