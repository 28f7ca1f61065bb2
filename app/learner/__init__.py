"""The learner of the sessions: what to do next (:mod:`.decide`), the one interpreter of it
(:mod:`.advance`), and the two backends that carry it out, in this process
(:mod:`.embedded`) or as jobs of ``tpq worker`` processes (:mod:`.jobs`, :mod:`.job_tasks`),
both behind :class:`.base.Learner`."""
