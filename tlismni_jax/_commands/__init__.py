"""The work of `tlismni simulate` and `tlismni fit` once `tlismni_jax.cli` has parsed and
checked their arguments (one module each; `tlismni paper`'s is `tlismni_jax.paper`)."""
