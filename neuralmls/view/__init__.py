"""``neuralmls view``: review and pose a rig in the browser.

:func:`bundle.build_view` makes, in memory, every file the page of one view needs (the
built page from ``static/``, the rig's portable graphs, the asset as plain buffers plus the
files three.js's loaders show with materials, precomputed logits for large meshes);
:class:`server.ViewServer` serves exactly those files on the loopback interface, and
:func:`bundle.write_export` writes them as a static folder. See docs/viewer.md.
"""
