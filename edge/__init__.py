"""The arm side: executes measure requests on one arm and answers with readings."""
