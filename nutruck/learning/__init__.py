"""nuTruck as a training environment and the learners trained in it: the batched environment over the closed-loop
engine (:mod:`.env`), CaRL's reward (:mod:`.reward`), a Gymnasium ``VectorEnv`` over it (:mod:`.vector_env`), PPO as
CaRL configures it (:mod:`.ppo`), and CaRL's training runs and evaluations (:mod:`.carl`)."""
