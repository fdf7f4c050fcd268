"""A fleet telepresence task: a robot faces a moving crew member at a standoff (see the TOML).

Run it with `cobot run examples/telepresence`, or `python examples/telepresence.py`, or
from code::

    from examples.telepresence import run
    result = run()
    print("\n".join(result.fleet.lines()))
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
