"""The inference service: action chunks from the serving policy (base or a site's adapter), outcomes and
demonstrations recorded into the memory, the adaptation trigger."""
