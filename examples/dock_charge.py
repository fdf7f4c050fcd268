"""A robot docks to a charging station, charges, undocks and flies back (see the TOML).

Run it with `cobot run examples/dock_charge`, or
`python examples/dock_charge.py`, or from code::

    from examples.dock_charge import run
    result = run(rerun="save:out/dock_charge.rrd")
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
