"""The planar testbed: two robots on an air-bearing table dock to each other and carry
a puck to a table-side dock (see the TOML).

Run it with `cobot run examples/planar_carry`, or `python examples/planar_carry.py`,
or from code::

    from examples.planar_carry import run
    result = run(rerun="save:out/planar_carry.rrd")
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
