# Filled in by the deployment issue: Zenoh router, metric service, trainer, sim workers, SAC client.
services: {}
