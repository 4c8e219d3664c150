"""``python -m occjax.synthetic --out DIR --frames N --seed S``."""

import sys

from occjax.synthetic.generate import main

if __name__ == "__main__":
    sys.exit(main())
