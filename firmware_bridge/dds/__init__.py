"""PX4's uXRCE-DDS bridge (v1.14 and later): IDL types, topic naming per release, links.

Importing this package needs nothing extra; the IDL types (:mod:`.types`, :mod:`.layout_v1_14`,
:mod:`.layout_v1_15`) and the links (:mod:`.link`) need Cyclone DDS's Python binding, the
``dds`` extra (``pip install 'ftc-companion[dds]'``). :mod:`.releases` names topics and
parses ``dds:`` URLs without it.
"""
