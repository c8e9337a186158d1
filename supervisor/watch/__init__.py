"""`clnet watch`: a live view of a run in the browser, as an observer of the bus.

- ``model.py`` — ``WatchModel``: pure state that folds bus events (liveliness tokens, agent
  replies, the halt) and run-record lines (steps.jsonl, summary.json) into one JSON view;
  ``scene_view`` (the network to draw); ``decode_replies`` (a reply payload, checked by the
  protocol's decoder). No zenoh, no HTTP, no files.
- ``bus.py`` — ``BusObserver``: the Zenoh adapter. It only subscribes (liveliness and
  publications); it declares no publisher, queryable or token and sends no query.
- ``tail.py`` — ``RecordTail``: follows a run record directory as the supervisor writes it.
- ``access.py`` — how to join a bus run, kept with its record (``<out>/watch/``: the
  observer's configuration, the run id; 0600): the launcher writes it, ``clnet watch
  --record DIR`` reads it.
- ``probe.py`` — ``python -m supervisor.watch.probe``: are these liveliness tokens up?
  (docker-compose.yml's healthchecks; liveliness subscribers only).
- ``http.py`` — ``WatchServer``: the standard library's HTTP server on 127.0.0.1 with the one
  page (``page.html``, inline JS and SVG, works offline) and its JSON endpoint.
"""
