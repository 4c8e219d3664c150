"""``python -m occjax.synthetic --out DIR --frames N --seed S``."""

from occjax import cli
from occjax.synthetic.generate import main

if __name__ == "__main__":
    cli.run(cli.entry_point(main))
