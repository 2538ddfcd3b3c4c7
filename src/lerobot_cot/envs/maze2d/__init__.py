"""D4RL's maze2d mazes (medium, large) on gymnasium-robotics' PointMaze, from starts with several equally
short routes: maps and gym id (:mod:`.maps`, no MuJoCo), the env (:mod:`.env`), its LeRobot env config
``--env.type=maze2d`` (:mod:`.configuration`), D4RL's q-iteration expert (:mod:`.expert`), the routes and
their classifier (:mod:`.routes`), the demonstration generator (:mod:`.demos`) and route-coloured path
plots (:mod:`.plots`)."""
