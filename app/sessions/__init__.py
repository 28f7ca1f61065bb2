"""Sessions, answers and their views: the service behind the REST API and ``tpq run``
(:mod:`.service`), its errors and tokens (:mod:`.errors`), the API's bodies (:mod:`.schemas`,
:mod:`.views`), the long polls (:mod:`.changes`) and what the storage can and cannot take
(:mod:`.storage`, :mod:`.storable`)."""
