"""The model lab: compare the model with every measurement of a survey (``compare``) and find
what physics it lacks (``diagnose``)."""
