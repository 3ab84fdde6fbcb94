"""classmap.sim_worker: MuJoCo mazes as Gymnasium environments and the worker that drives them."""
