"""Fleet mode: several identical replicas sharing cameras, profiles, events and tickets
through Redis (``MOHE_REDIS_URL``).

Self-contained: imports only ``app.core`` and the Redis client. Sources, events and the
API sit above it and wire themselves to its interfaces:

- :mod:`app.fleet.leases`: camera ownership by lease with an epoch that fences stale holders;
- :mod:`app.fleet.membership`: the heartbeat set of live replicas;
- :mod:`app.fleet.placement`: which replica should own which camera (pure);
- :mod:`app.fleet.replica`: the coordinator loop that ties the three together;
- :mod:`app.fleet.store`: profiles in Redis, with a revision counter and a control stream;
- :mod:`app.fleet.tickets`, :mod:`app.fleet.events`, :mod:`app.fleet.history`: single-use
  WebSocket tickets, every replica's events, and per-camera track history.
"""
