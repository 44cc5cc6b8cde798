"""Files: trials (:mod:`.trials`: TRC and C3D), recorded sessions (:mod:`.record`) and recorded files as cameras
(:mod:`.files`)."""
