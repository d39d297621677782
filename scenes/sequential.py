"""The sequential multi-object pushing task (the paper's evaluation), headless on CPU or GPU.

python scenes/sequential.py --device cpu --controller hybrid --checkpoint RUN_DIR --output-path run.usd
"""

import sys

from mgwarp.cli.scene import main

if __name__ == "__main__":
    sys.exit(main("sequential"))
