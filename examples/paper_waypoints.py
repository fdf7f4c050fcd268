"""The paper's waypoint navigation with sensor noise, one robot over Zenoh (see the TOML).

Run it with `cobot run examples/paper_waypoints`, or
`python examples/paper_waypoints.py`, or from code::

    from examples.paper_waypoints import run
    result = run(rerun="save:out/paper_waypoints.rrd")
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
