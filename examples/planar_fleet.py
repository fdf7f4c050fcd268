"""Fleet tasks (a transport and a goto) on the planar air-bearing table (see the TOML).

Run it with `cobot run examples/planar_fleet`, or `python examples/planar_fleet.py`,
or from code::

    from examples.planar_fleet import run
    result = run(rerun="save:out/planar_fleet.rrd")
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
