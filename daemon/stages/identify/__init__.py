"""Marker identification: labelling the static pose from the marker set's geometry (:mod:`.labelling`), and
tracking labels frame to frame (:mod:`.tracking`)."""
