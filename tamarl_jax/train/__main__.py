import tamarl_jax  # noqa: F401  (the XLA CPU flag, before jax)
from tamarl_jax.train.cli import main

if __name__ == "__main__":
    main()
