"""nbval runs every notebook here with the repository's environment: CI selects the short budget."""
import os

os.environ.setdefault("VDEPTH_FAST", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
