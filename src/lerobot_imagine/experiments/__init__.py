"""The paper's experiments as phases whose results are kept on disk
(:mod:`.phase_records`), the paper's own numbers (:mod:`.paper_numbers`) and the tables and
figures made from both (:mod:`.report`); ``lerobot-imagine reproduce`` runs them."""
