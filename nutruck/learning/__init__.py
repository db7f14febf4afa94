"""nuTruck as a training environment: the batched environment over the closed-loop engine (:mod:`.env`), CaRL's
reward (:mod:`.reward`), a Gymnasium ``VectorEnv`` over it (:mod:`.gym`), PPO as CaRL configures it (:mod:`.ppo`)."""
