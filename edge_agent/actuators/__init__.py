"""What turns a turnbuckle: the interface (``base``), the built-in plug-ins (``simulation``,
``operator``, ``serial``) and how a plug-in is found and chosen (``plugins``)."""
