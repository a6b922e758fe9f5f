"""Product writers (stage ``writer``): ``cog`` (DSM, count, true ortho), ``laz`` (dense
cloud), ``geojson`` (cameras, clusters, markers), ``poses`` (``poses.json``) and ``report``
(``report.json`` + ``report.html``). Each module registers itself."""
