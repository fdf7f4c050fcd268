"""A fleet transport task: one robot grasps a box and takes it to a shelf (see the TOML).

Run it with `cobot run examples/transport`, or `python examples/transport.py`, or
from code::

    from examples.transport import run
    result = run()
    print("\n".join(result.fleet.lines()))
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
