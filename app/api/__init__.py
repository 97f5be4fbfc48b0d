"""The HTTP API: the app and its lifespan (`app`), the routes (`routes`), what runs beside
the request path (`runtime`) and the one way cameras change at run time (`changes`)."""
